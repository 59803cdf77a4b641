"""The built-in :class:`~rl_service.interfaces.SceneSimulator`: MuJoCo plus the three tasks.

Composes the resident-scene physics (:class:`~sim_worker.simulator.MujocoSceneSimulator`)
with the task objects; the Gymnasium env and the simulator worker both drive this class.
"""

from __future__ import annotations

import importlib

import numpy as np

from rl_service.config import NavrlConfig
from rl_service.families import FAMILIES
from rl_service.interfaces import ExpertLabel, SimStep
from rl_service.tokens.vocab import Vocabulary
from sim_worker.simulator import MujocoSceneSimulator, SceneCache
from sim_worker.tasks.base import NavTask

__all__ = ["TASKS", "MujocoEpisodeSim"]


def _task_class(spec: str) -> type[NavTask]:
    """The class a ``module:Class`` spec of the registry names."""
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


TASKS: dict[str, type[NavTask]] = {f.name: _task_class(f.task_class) for f in FAMILIES}


class MujocoEpisodeSim:
    """Episodes of any task in one resident MuJoCo scene.

    Args:
        cfg: Config (rendering size, decision period, rewards, camera randomisation).
        embodiment: ``"wheeled"`` or ``"legged"``; default ``cfg.sim.embodiment``.
        cache: Scene assets shared with the worker's other simulators.
        randomize_camera: The paper's per-episode camera randomisation; None (the sim
            workers' setting): ``cfg.sim.randomize_camera``.
    """

    def __init__(
        self,
        cfg: NavrlConfig,
        embodiment: str | None = None,
        cache: SceneCache | None = None,
        randomize_camera: bool | None = None,
    ) -> None:
        s = cfg.sim
        self.cfg = cfg
        self.vocab = Vocabulary.from_config(cfg.tokens)
        self.sim = MujocoSceneSimulator(
            embodiment or s.embodiment,
            s.image_width,
            s.image_height,
            cfg.rvq.dt,
            s.decision_period,
            cache,
        )
        self.randomize_camera = randomize_camera
        self._tasks: dict[str, NavTask] = {}
        self.task: NavTask | None = None

    @property
    def scene_hash(self) -> str:
        """Hash of the resident scene's content ("" before the first scene is loaded)."""
        return self.sim.scene_hash if self.sim._res is not None else ""  # noqa: SLF001

    def load_scene(self, scene_id: str) -> bool:
        """Make a scene resident; True if it had to be built."""
        return self.sim.load_scene(scene_id)

    def reset(self, task: str, episode_seed: int) -> tuple[np.ndarray, str]:
        """Start an episode of ``task`` in the resident scene."""
        if task not in TASKS:
            raise ValueError(f"task: expected one of {list(TASKS)}, got {task!r}")
        if task not in self._tasks:
            self._tasks[task] = TASKS[task](self.sim, self.cfg, self.vocab, self.randomize_camera)
        self.task = self._tasks[task]
        instruction = self.task.reset(episode_seed)
        return self.sim.render(), instruction

    def execute(self, waypoints: np.ndarray, stop: bool) -> SimStep:
        """Execute one decision of the running episode."""
        if self.task is None:
            raise RuntimeError("no episode running: call reset(task, seed) first")
        report = self.task.step(waypoints, stop)
        return SimStep(
            self.sim.render(),
            report.events,
            report.terminated,
            report.truncated,
            report.reward,
            report.info.get("metrics", {}),
            report.info.get("reward_terms", {}),
        )

    def expert(self) -> ExpertLabel:
        """The oracle's label for the current state."""
        if self.task is None:
            raise RuntimeError("no episode running: call reset(task, seed) first")
        chunk, labels = self.task.oracle()
        return ExpertLabel(chunk.z, chunk.waypoints, chunk.stop, labels.apos, labels.opos)
