"""Gymnasium environments: ``navrl/VLN-v0``, ``navrl/ObjectNav-v0``, ``navrl/Tracking-v0``.

One env keeps one simulator with one resident scene; ``reset`` switches scenes only when the
episode asks for another one (``options={"scene_id": ...}``, or the scene the seed picks from
the split). Observation: ``{"rgb": uint8 [H, W, 3], "instruction": str}``. Action, in one of
two modes:

- token mode (a tokenizer is given): ``MultiDiscrete([P, P, K, K, K])``, the family indices
  of the 5 decision tokens (``P = H_g W_g + 3`` pointing indices, ``K`` codes per RVQ level);
  the codes are decoded by the RVQ tokenizer; a stop is the reserved stop index in either
  pointing channel.
- waypoint mode (no tokenizer): ``{"waypoints": Box [10, 3], "stop": Discrete(2)}``, decoded
  waypoints ``(x, y, theta)`` in the robot frame.

``info`` carries the events of the decision, the oracle's labels for the new state (expert
chunk, pointing indices) when ``oracle_labels=True``, and at the end the metrics and the
reward terms. The reward is the terminal reward on the last decision and 0 before, as the
paper assigns one scalar per episode.
"""

from __future__ import annotations

import string
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rl_service.config import NavrlConfig, load_config
from rl_service.families import FAMILIES
from rl_service.net.messages import EVENT_NAMES
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import Vocabulary
from sim_worker.episode_sim import TASKS, MujocoEpisodeSim
from sim_worker.scenes import scene_ids

__all__ = ["ENV_IDS", "TASKS", "NavEnv", "register_envs"]

ENV_IDS = {f.name: f.gym_id for f in FAMILIES}  # family name -> Gymnasium id
CHARSET = string.printable


class NavEnv(gym.Env):
    """A navigation task in a resident MuJoCo scene.

    Args:
        task: ``"vln"``, ``"objectnav"`` or ``"tracking"``.
        split: Scene split the seeds draw from (``train``, ``val_seen``, ``val_unseen``).
        num_scenes: Scenes in the split's rotation (seed ``s`` uses scene ``s % num_scenes``).
        scene_id: Pin one scene (overrides the rotation).
        embodiment: ``"wheeled"`` or ``"legged"``; default from config.
        tokenizer: RVQ tokenizer (object or safetensors path) for token mode; None for
            waypoint mode.
        config: Config (path, object or None for defaults).
        randomize_camera: The paper's per-episode camera randomisation; None:
            ``sim.randomize_camera`` of the config (what the sim workers, ``navrl pool``,
            ``navrl collect`` and ``navrl eval`` use, so a seed is the same episode in each).
        oracle_labels: Put the expert's labels for each new state in ``info``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}

    def __init__(
        self,
        task: str = "objectnav",
        split: str = "train",
        num_scenes: int = 50,
        scene_id: str | None = None,
        embodiment: str | None = None,
        tokenizer: RVQTokenizer | str | None = None,
        config: NavrlConfig | str | None = None,
        randomize_camera: bool | None = None,
        oracle_labels: bool = False,
        render_mode: str | None = "rgb_array",
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"task: expected one of {list(TASKS)}, got {task!r}")
        self.cfg = config if isinstance(config, NavrlConfig) else load_config(config)
        self.vocab = Vocabulary.from_config(self.cfg.tokens)
        self.tokenizer = RVQTokenizer.load(tokenizer) if isinstance(tokenizer, str) else tokenizer
        s = self.cfg.sim
        self.episodes = MujocoEpisodeSim(self.cfg, embodiment, randomize_camera=randomize_camera)
        self.sim = self.episodes.sim  # physics, pixels and the grid, for tools and benchmarks
        self.task_name, self.split, self.num_scenes = task, split, num_scenes
        self.scene_id = scene_id
        self.oracle_labels = oracle_labels
        self.render_mode = render_mode
        h, w = s.image_height, s.image_width
        self.observation_space = spaces.Dict(
            {
                "rgb": spaces.Box(0, 255, (h, w, 3), np.uint8),
                "instruction": spaces.Text(max_length=512, min_length=0, charset=CHARSET),
            }
        )
        horizon = self.cfg.rvq.horizon
        if self.tokenizer is None:
            self.action_space = spaces.Dict(
                {
                    "waypoints": spaces.Box(-5.0, 5.0, (horizon, 3), np.float32),
                    "stop": spaces.Discrete(2),
                }
            )
        else:
            p, k = self.vocab.pointing_size, self.tokenizer.codebook_size
            self.action_space = spaces.MultiDiscrete([p, p] + [k] * self.tokenizer.levels)
        self._frame = np.zeros((h, w, 3), np.uint8)

    # --- gymnasium API ---------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode; ``options`` may pin ``scene_id`` and ``episode_seed``."""
        super().reset(seed=seed)
        options = options or {}
        episode_seed = int(
            options.get(
                "episode_seed", seed if seed is not None else self.np_random.integers(2**31)
            )
        )
        scene = options.get("scene_id") or self.scene_id
        if scene is None:
            scene = scene_ids(self.split, self.num_scenes)[episode_seed % self.num_scenes]
        switched = self.episodes.load_scene(scene)
        self._frame, instruction = self.episodes.reset(self.task_name, episode_seed)
        task = self.task
        episode_type = getattr(task, "kind", None) or getattr(task, "vocab_split", None)
        episode_type = episode_type or getattr(task, "variant", "")
        info = {
            "scene_type": self.sim.spec.scene_type,
            "episode_type": episode_type,
            "scene_id": scene,
            "scene_hash": self.sim.scene_hash,
            "scene_switched": switched,
            "episode_seed": episode_seed,
            "task": self.task_name,
        }
        if self.oracle_labels:
            info["oracle"] = self._oracle_info()
        return {"rgb": self._frame, "instruction": instruction}, info

    def step(self, action: Any):
        """Execute one decision; returns ``(obs, reward, terminated, truncated, info)``."""
        waypoints, stop = self._decode(action)
        step = self.episodes.execute(waypoints, stop)
        self._frame = step.frame
        info: dict[str, Any] = {
            "events": {name: bool(step.events & bit) for bit, name in EVENT_NAMES.items()},
            "step": self.task.steps,
        }
        if step.done:
            info["metrics"], info["reward_terms"] = step.metrics, step.reward_terms
        elif self.oracle_labels:
            info["oracle"] = self._oracle_info()
        obs = {"rgb": self._frame, "instruction": self.task.instruction}
        return obs, float(step.reward), step.terminated, step.truncated, info

    @property
    def task(self):
        """The running task object (episode state, oracle)."""
        return self.episodes.task

    def render(self) -> np.ndarray:
        """The last egocentric frame."""
        return self._frame

    def close(self) -> None:
        """Release the renderer."""
        if self.sim._res is not None:  # noqa: SLF001
            self.sim._res.renderer.close()  # noqa: SLF001
            self.sim._res = None  # noqa: SLF001

    # --- helpers ---------------------------------------------------------------------------

    def _decode(self, action: Any) -> tuple[np.ndarray, bool]:
        if self.tokenizer is None:
            if not isinstance(action, dict) or "waypoints" not in action:
                raise ValueError(
                    f"action: expected {{'waypoints': [T, 3], 'stop': 0|1}}, got {action!r}"
                )
            return np.asarray(action["waypoints"], np.float64), bool(int(action.get("stop", 0)))
        a = np.asarray(action, dtype=np.int64).ravel()
        nvec = self.action_space.nvec
        if a.shape != nvec.shape or (a < 0).any() or (a >= nvec).any():
            raise ValueError(
                f"action: expected family indices within {nvec.tolist()}, got {a.tolist()}"
            )
        stop_index = self.vocab.reserved("stop")
        stop = bool(a[0] == stop_index or a[1] == stop_index)
        return self.tokenizer.decode_waypoints(a[None, 2:])[0], stop

    def _oracle_info(self) -> dict[str, Any]:
        chunk, labels = self.task.oracle()
        out: dict[str, Any] = {
            "z": chunk.z,
            "waypoints": chunk.waypoints,
            "stop": chunk.stop,
            "apos": labels.apos,
            "opos": labels.opos,
            "apos_uv": labels.apos_uv,
            "opos_uv": labels.opos_uv,
        }
        if self.tokenizer is not None:
            out["codes"] = self.tokenizer.encode(chunk.z[None])[0]
        return out


def register_envs() -> None:
    """Register the env of every task family with Gymnasium (idempotent)."""
    for task, env_id in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="sim_worker.env:NavEnv", kwargs={"task": task})
