"""Object goal navigation, closed and open vocabulary (HM3D-OVON-style splits).

An episode names a category (or a synonym of one); success is a stop within
``rewards.obj.success_radius`` (1.0 m) of any instance's footprint, measured geodesically.
On training scenes goals are seen categories; on validation scenes an episode seed picks the
vocabulary split: ``seen``, ``synonym`` (a new word for a seen category) or ``unseen``.

Metrics: SR, SPL, d_T (distance to goal at the end), plus the vocabulary split.
Reward: ``reward_obj`` (paper eq. reward-obj).
"""

from __future__ import annotations

import numpy as np

from rl_service.interfaces import EpisodeSamplingError
from sim_worker.embodiment import wrap_angle
from sim_worker.metrics import spl
from sim_worker.oracle import OracleChunk, follow_path, turn_chunk, zero_chunk
from sim_worker.rewards import RewardTerms, reward_obj
from sim_worker.scenes import SEEN, SYNONYMS, UNSEEN
from sim_worker.simulator import ExecOutcome
from sim_worker.tasks.base import NavTask
from sim_worker.tasks.goals import footprint_distance, object_field, object_point

__all__ = ["ObjectNavTask"]

VOCAB_SPLITS = ("seen", "synonym", "unseen")
TEMPLATES = (
    "Find the {w}.",
    "Go to a {w} and stop next to it.",
    "Search for the {w}.",
    "Navigate to the {w}.",
    "Where is the {w}? Go there.",
)
ORACLE_REACH = 0.5  # m from the footprint where the expert stops (success radius is 1.0 m)


class ObjectNavTask(NavTask):
    """Find an object of a named category."""

    name = "objectnav"

    def _sample(self) -> np.ndarray:
        spec, grid = self.sim.spec, self.sim.grid
        present = spec.categories()
        if spec.split == "train":
            mode = "seen"
        else:
            mode = VOCAB_SPLITS[self.seed % 3]
        words: list[tuple[str, str]] = []  # (word, category)
        if mode == "seen":
            words = [(c, c) for c in present if c in SEEN]
        elif mode == "synonym":
            words = [(w, c) for w, c in SYNONYMS.items() if c in present]
        else:
            words = [(c, c) for c in present if c in UNSEEN]
        if not words:  # the scene lacks that split's categories: fall back to seen ones
            mode, words = "seen", [(c, c) for c in present if c in SEEN]
        for _ in range(50):
            word, cat = words[self.rng.integers(len(words))]
            goals = [o for o in spec.objects if o.category == cat]
            field = object_field(grid, goals, self.cfg.rewards.obj.success_radius)
            if not np.isfinite(field).any():
                continue
            start = grid.sample_free(
                self.rng, 1, lambda p, f=field: 2.5 <= grid.distance_at(f, p) <= 18
            )[0]
            break
        else:
            raise EpisodeSamplingError(f"{spec.scene_id}: no reachable object goal")
        self.category, self.word, self.vocab_split = cat, word, mode
        self.goals = goals
        self.field = field
        self.near = object_field(grid, goals, ORACLE_REACH)
        self.d0 = grid.distance_at(field, start)
        self.d_min = self.d0
        self.instruction = TEMPLATES[int(self.rng.integers(len(TEMPLATES)))].format(w=word)
        return np.array([start[0], start[1], self.rng.uniform(-np.pi, np.pi)])

    def _goal_distance(self) -> float:
        return self.sim.grid.distance_at(self.field, self.sim.pose()[:2])

    def _nearest_goal(self):
        pos = self.sim.pose()[:2]
        return min(self.goals, key=lambda o: float(footprint_distance(o, pos)))

    def _oracle_chunk(self) -> OracleChunk:
        pose = self.sim.pose()
        if self.sim.grid.distance_at(self.near, pose[:2]) <= 0.05 or self._goal_distance() <= 0.55:
            goal = self._nearest_goal()
            bearing = float(
                wrap_angle(np.arctan2(goal.pos[1] - pose[1], goal.pos[0] - pose[0]) - pose[2])
            )
            if abs(bearing) > np.radians(25):
                return turn_chunk(bearing, self.sim.embodiment, self.sim.dt)
            return zero_chunk(stop=True)
        path = self.sim.grid.shortest_path(self.near, pose[:2])
        return follow_path(pose, path, self.sim.embodiment, self.sim.dt)

    def _object_point(self):
        goal = self._nearest_goal()
        geoms = {self.sim.geom_id(f"obj_{goal.uid}")}
        return object_point(goal), geoms

    def _after_step(self, outcome: ExecOutcome, plan: np.ndarray, stop: bool) -> tuple[bool, bool]:
        self.d_min = min(self.d_min, self._goal_distance())
        return stop, False

    def _finish(self, truncated: bool) -> tuple[dict[str, float], RewardTerms]:
        d_final = self._goal_distance()
        d_final = d_final if np.isfinite(d_final) else 100.0
        success = self.stopped and d_final <= self.cfg.rewards.obj.success_radius
        length = self.path_length
        terms = reward_obj(success, self.d0, length, d_final, self.cfg.rewards.obj)
        metrics = {
            "success": float(success),
            "spl": spl(success, self.d0, length),
            # came within the success radius at some decision (stopping there would succeed)
            "os": float(self.d_min <= self.cfg.rewards.obj.success_radius),
            "d_final": d_final,
            "d_initial": self.d0,
            "path_length": length,
            "steps": float(self.steps),
            "collision": float(self.collided),
            # the goal in the first view / in view from the start spot at some heading
            "goal_first_view": float(self.goal_at_start[0]),
            "goal_from_start": float(self.goal_at_start[1]),
        }
        return metrics, terms
