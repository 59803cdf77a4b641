"""A known-answer probe task: the frame fixes the correct turn (``navrl bench learn``).

:class:`ProbeSim` implements :class:`rl_service.interfaces.SceneSimulator` without physics.
Each decision's frame shows one bright rectangle, in the left or the right half of the
view (drawn per decision from the episode seed); the decision is correct when the decoded
chunk turns toward it: the sign of its final heading ``waypoints[-1, 2]`` (robot frame,
counter-clockwise positive, so left is positive) is the cue's side. A wrong decision or a
stop ends the episode as a failure; :data:`DECISIONS` correct decisions in a row end it as
a success. The cue sides are independent fair coins, so a policy that ignores the frame
succeeds with probability at most ``0.5 ** DECISIONS`` (:data:`CHANCE`, 12.5%), whatever
its left/right bias (stops and straight chunks only lower it).

The cue's hue says its side too: warm (red to yellow) on the left, cool (cyan to blue) on
the right, at random shades. A position-only cue is a symmetry a randomly initialised ViT
breaks slowly: with perfect labels, supervised, the tiny preset needed ~90 steps of 32
frames before its left/right output moved at all (and GRPO did not move it in 60-80
iterations), against ~10 steps with the hue; the probe checks the RL loop, not vision.

Terminal reward: the fraction of the episode's decisions that were correct,
``correct / DECISIONS`` (1 on success). It orders the failures by how far they got, so a
group of G rollouts has distinct rewards far more often than with success alone (under a
policy at chance, all G = 8 successes are 0 in 34% of the groups, all 8 fractions are
equal in 0.4%), which is what GRPO learns from.

Scenes are ids ``probe-<split>-<index>`` (split ``train``, ``val_seen`` or ``val_unseen``,
index 4 digits); the scene salts the episode draws and tints the background, nothing else.
Everything is deterministic in (scene, seed).

Offers:
    ProbeSim, probe_scene_hash, parse_probe_scene, TASK, DECISIONS, CHANCE, INSTRUCTION.
"""

from __future__ import annotations

import hashlib
import re

import numpy as np

from rl_service.config import NavrlConfig
from rl_service.interfaces import ExpertLabel, SimStep
from rl_service.net.messages import EVENT_LARGE_TURN, EVENT_STOP
from rl_service.tokens.pointing import grid_index
from rl_service.tokens.rvq import integrate_se2

__all__ = [
    "CHANCE",
    "DECISIONS",
    "INSTRUCTION",
    "TASK",
    "ProbeSim",
    "parse_probe_scene",
    "probe_scene_hash",
]

TASK = "probe"
DECISIONS = 3  # decision steps of a successful episode
CHANCE = 0.5**DECISIONS  # best success of a policy that ignores the frame
INSTRUCTION = "turn toward the bright square"
LARGE_TURN = np.pi / 4  # rad, a final heading this large counts as a large turn (as the tasks)
SPLITS = ("train", "val_seen", "val_unseen")
_SCENE = re.compile(r"probe-(train|val_seen|val_unseen)-(\d{4})")
EXPERT_SPEED = 0.3  # m/s, forward speed of the expert's turning chunk
EXPERT_TURN_RATE = 1.0  # rad/s, turn rate of the expert's chunk


def parse_probe_scene(scene_id: str) -> tuple[str, int]:
    """``probe-<split>-<index>`` -> ``(split, index)``.

    Raises:
        ValueError: Not a probe scene id; the message names it and the expected form.
    """
    m = _SCENE.fullmatch(scene_id) if isinstance(scene_id, str) else None
    if m is None:
        raise ValueError(
            f"probe scene: expected an id like 'probe-train-0007' (split one of "
            f"{list(SPLITS)}, 4-digit index), got {scene_id!r}"
        )
    return m.group(1), int(m.group(2))


def probe_scene_hash(scene_id: str) -> str:
    """Deterministic hash of a probe scene id (16 hex digits), as pool entries record it."""
    parse_probe_scene(scene_id)
    return hashlib.sha256(f"navrl-probe|{scene_id}".encode()).hexdigest()[:16]


class ProbeSim:
    """Episodes of the probe task in one (trivial) resident scene.

    Args:
        cfg: Config: ``sim.image_height`` / ``image_width`` (frame size), ``sim.max_steps``
            (truncates an episode whose budget is below :data:`DECISIONS`), ``rvq.horizon``
            and ``rvq.dt`` (the expert's chunk), ``tokens.grid_rows`` / ``grid_cols`` (the
            expert's pointing indices).
    """

    def __init__(self, cfg: NavrlConfig) -> None:
        self.cfg = cfg
        self.height, self.width = cfg.sim.image_height, cfg.sim.image_width
        self.scene_id: str | None = None
        self._scene: tuple[int, int] = (0, 0)  # (split index, scene index)
        self._tint = np.zeros(3)
        self._cues: list[tuple[int, int, int, int, int]] = []  # side, top, left, h, w
        self._colours: np.ndarray = np.zeros((0, 3))
        self._noise_seed: tuple[int, ...] = ()
        self._step = 0
        self._correct = 0
        self._done = True

    @property
    def scene_hash(self) -> str:
        """Hash of the resident scene id ("" before the first scene is loaded)."""
        return probe_scene_hash(self.scene_id) if self.scene_id is not None else ""

    def load_scene(self, scene_id: str) -> bool:
        """Make a probe scene resident; True if it was not already.

        Raises:
            ValueError: ``scene_id`` is not a probe scene id (the message names it).
        """
        split, index = parse_probe_scene(scene_id)
        if scene_id == self.scene_id:
            return False
        self.scene_id, self._scene = scene_id, (SPLITS.index(split), index)
        self._tint = np.random.default_rng([7, *self._scene]).uniform(0.0, 30.0, 3)
        self._done = True
        return True

    def reset(self, task: str, episode_seed: int) -> tuple[np.ndarray, str]:
        """Start an episode: draw the cue of every decision from (scene, seed)."""
        if task != TASK:
            raise ValueError(f"task: the probe simulator runs only {TASK!r}, got {task!r}")
        if self.scene_id is None:
            raise RuntimeError("no scene resident: call load_scene('probe-train-0000') first")
        if not isinstance(episode_seed, int | np.integer) or episode_seed < 0:
            raise ValueError(f"episode_seed: expected an int >= 0, got {episode_seed!r}")
        rng = np.random.default_rng([*self._scene, int(episode_seed)])
        h, w = self.height, self.width
        half = w // 2
        self._cues = []
        for side in np.where(rng.random(DECISIONS) < 0.5, 1, -1):  # +1 left, -1 right
            ch = int(rng.integers(max(2, h // 2), max(3, 9 * h // 10) + 1))
            cw = int(rng.integers(max(2, 3 * half // 5), max(3, 19 * half // 20) + 1))
            top = int(rng.integers(0, h - ch + 1))
            left = int(rng.integers(0, half - cw + 1)) + (0 if side > 0 else w - half)
            self._cues.append((int(side), top, left, ch, cw))
        warm = rng.uniform((220.0, 40.0, 30.0), (255.0, 200.0, 70.0), (DECISIONS, 3))  # RGB
        sides = np.array([c[0] for c in self._cues])[:, None]
        self._colours = np.where(sides > 0, warm, warm[:, ::-1])  # left warm, right cool
        self._noise_seed = (*self._scene, int(episode_seed))
        self._step, self._correct, self._done = 0, 0, False
        return self._frame(0), INSTRUCTION

    def _frame(self, k: int) -> np.ndarray:
        """``[H, W, 3]`` uint8: dim noise on the scene's tint and cue ``k`` drawn bright."""
        rng = np.random.default_rng([*self._noise_seed, k])
        img = rng.uniform(10.0, 50.0, (self.height, self.width, 3)) + self._tint  # [H, W, 3]
        _, top, left, ch, cw = self._cues[min(k, DECISIONS - 1)]
        img[top : top + ch, left : left + cw] = self._colours[min(k, DECISIONS - 1)]
        return np.clip(img, 0, 255).astype(np.uint8)

    def execute(self, waypoints: np.ndarray, stop: bool) -> SimStep:
        """Score one decision: correct if it does not stop and turns toward the cue.

        Raises:
            RuntimeError: No episode running.
            ValueError: ``waypoints`` not a finite ``[T, 3]`` array.
        """
        if self._done:
            raise RuntimeError("no episode running: call reset('probe', seed) first")
        wp = np.asarray(waypoints, dtype=np.float64)
        if wp.ndim != 2 or wp.shape[0] < 1 or wp.shape[1] != 3 or not np.isfinite(wp).all():
            raise ValueError(f"waypoints: expected a finite [T, 3] array, got shape {wp.shape}")
        heading = float(wp[-1, 2])  # rad, final heading of the chunk, left positive
        side = self._cues[self._step][0]
        correct = not stop and np.sign(heading) == side
        events = EVENT_STOP if stop else 0
        if abs(heading) >= LARGE_TURN:
            events |= EVENT_LARGE_TURN
        self._step += 1
        self._correct += int(correct)
        success = correct and self._correct == DECISIONS
        terminated = not correct or success
        truncated = not terminated and self._step >= self.cfg.sim.max_steps
        self._done = terminated or truncated
        frame = self._frame(self._step if not self._done else self._step - 1)
        if not self._done:
            return SimStep(frame, events, False, False, 0.0)
        reward = self._correct / DECISIONS
        metrics = {
            "success": float(success),
            "correct": float(self._correct),
            "decisions": float(self._step),
            "stopped": float(bool(stop)),
        }
        terms = {"reward_total": reward, "reward_correct_fraction": reward}
        return SimStep(frame, events, terminated, truncated, reward, metrics, terms)

    def expert(self) -> ExpertLabel:
        """The correct decision: a forward arc turning toward the cue, pointing at its centre.

        Raises:
            RuntimeError: No episode running.
        """
        if self._done:
            raise RuntimeError("no episode running: call reset('probe', seed) first")
        side, top, left, ch, cw = self._cues[self._step]
        r = self.cfg.rvq
        dth = np.full(r.horizon, side * EXPERT_TURN_RATE * r.dt)  # [T] rad per step
        # exact arc of a unicycle at (EXPERT_SPEED, turn rate) over one step, robot frame
        s, c = np.sin(dth) / dth, (1.0 - np.cos(dth)) / dth
        z = np.stack([EXPERT_SPEED * r.dt * s, EXPERT_SPEED * r.dt * c, dth], -1)  # [T, 3]
        u, v = (left + cw / 2) / self.width, (top + ch / 2) / self.height
        cell = int(grid_index(u, v, self.cfg.tokens.grid_rows, self.cfg.tokens.grid_cols))
        waypoints = integrate_se2(z)  # [T, 3]
        return ExpertLabel(z.astype(np.float32), waypoints.astype(np.float32), False, cell, cell)
