"""Instruction following (VLN) with rule-template instructions (INSIGHT-Bench style).

The goal location is the free space next to a landmark object, described by an instruction
of one of five types (:mod:`sim_worker.tasks.instructions`). As INSIGHT-Bench, the start spot
sees the landmark at one of ``sim.vln_start_headings`` (4) headings; the start heading is
random. ``d_T`` is the geodesic distance from the final position to that location; success
is a stop with ``d_T <= rewards.vln.success_radius`` (3.0 m). The reference path is the
geodesic shortest path from the start.

Metrics: NE, OS, SR, SPL, nDTW (threshold 3.0 m), with the instruction and scene types for
the success matrix. Reward: ``reward_vln`` (paper eq. reward-vln).
"""

from __future__ import annotations

import numpy as np

from rl_service.interfaces import EpisodeSamplingError
from sim_worker.embodiment import wrap_angle
from sim_worker.metrics import ndtw, oracle_success, spl
from sim_worker.oracle import OracleChunk, follow_path, turn_chunk, zero_chunk
from sim_worker.rewards import RewardTerms, reward_vln
from sim_worker.scenes import ObjectInstance
from sim_worker.simulator import ExecOutcome
from sim_worker.tasks.base import NavTask
from sim_worker.tasks.goals import object_field
from sim_worker.tasks.instructions import INSTRUCTION_TYPES, make_instruction

__all__ = ["VLNTask"]

GOAL_REACH = 0.6  # m from the landmark's footprint: the goal location
MAX_ATTEMPTS = 150  # (target, start) draws before giving up on a seed


def _resample(path: np.ndarray, step: float = 0.25) -> np.ndarray:
    """Points every ``step`` metres of arc length along a polyline (its ends included)."""
    if len(path) < 2:
        return np.asarray(path, dtype=np.float64).reshape(-1, 2)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.append(np.arange(0.0, arc[-1], step), arc[-1])
    return np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], axis=1)


class VLNTask(NavTask):
    """Follow a natural-language instruction to a goal location."""

    name = "vln"

    def _sample(self) -> np.ndarray:
        spec, grid = self.sim.spec, self.sim.grid
        preferred = INSTRUCTION_TYPES[self.seed % len(INSTRUCTION_TYPES)]
        objects = list(spec.objects)
        headings = self.cfg.sim.vln_start_headings
        for attempt in range(MAX_ATTEMPTS):
            kind = preferred if attempt < MAX_ATTEMPTS * 2 // 3 else "base"
            target = objects[int(self.rng.integers(len(objects)))]
            field = object_field(grid, [target], GOAL_REACH)  # cached on the scene's grid
            if not np.isfinite(field).any():
                continue
            start = grid.sample_free(self.rng, 1)[0]
            d0 = grid.distance_at(field, start)
            if not 3.0 <= d0 <= 20.0:
                continue
            pose = np.array([start[0], start[1], self.rng.uniform(-np.pi, np.pi)])
            if headings and not self._target_visible_from(target, pose, headings):
                continue
            same = [o for o in objects if o.category == target.category]
            dists = {
                o.uid: grid.distance_at(object_field(grid, [o], GOAL_REACH), start) for o in same
            }
            text = make_instruction(kind, target, spec, pose, dists, self.rng)
            if text is not None:
                break
        else:
            raise EpisodeSamplingError(f"{spec.scene_id}: could not make a VLN episode")
        self.target, self.kind, self.field, self.d0 = target, kind, field, d0
        self.instruction = text
        self.reference = _resample(grid.shortest_path(field, start))
        self.distances = [d0]
        return pose

    def _target_visible_from(self, target: ObjectInstance, pose: np.ndarray, headings: int) -> bool:
        """Whether ``target`` is in view from ``pose``'s spot at one of ``headings`` headings.

        INSIGHT-Bench draws "a start pose from which [the target] is visible in at least one
        offline inventory view" (4 headings); the policy still starts at a random heading,
        so the target need not be in its first view.
        """
        self.target = target  # what _object_point looks at
        self.sim.set_pose(pose)
        return self.goal_visibility(headings)[1]

    def _goal_distance(self) -> float:
        d = self.sim.grid.distance_at(self.field, self.sim.pose()[:2])
        return d if np.isfinite(d) else 100.0

    def _oracle_chunk(self) -> OracleChunk:
        pose = self.sim.pose()
        if self._goal_distance() <= GOAL_REACH:
            t = self.target
            bearing = float(
                wrap_angle(np.arctan2(t.pos[1] - pose[1], t.pos[0] - pose[0]) - pose[2])
            )
            if abs(bearing) > np.radians(30):
                return turn_chunk(bearing, self.sim.embodiment, self.sim.dt)
            return zero_chunk(stop=True)
        path = self.sim.grid.shortest_path(self.field, pose[:2])
        return follow_path(pose, path, self.sim.embodiment, self.sim.dt)

    def _object_point(self):
        t = self.target
        goal = np.array([t.pos[0], t.pos[1], 0.6 * t.size[2]])
        return goal, {self.sim.geom_id(f"obj_{t.uid}")}

    def _after_step(self, outcome: ExecOutcome, plan: np.ndarray, stop: bool) -> tuple[bool, bool]:
        self.distances.append(self._goal_distance())
        return stop, False

    def _finish(self, truncated: bool) -> tuple[dict[str, float], RewardTerms]:
        c = self.cfg.rewards.vln
        d_final = self._goal_distance()
        success = self.stopped and d_final <= c.success_radius
        timeout = truncated and not self.stopped
        path = _resample(np.asarray(self.path))  # same 0.25 m spacing as the reference
        score = ndtw(path, self.reference, threshold=3.0)
        terms = reward_vln(success, score, d_final, timeout, c)
        length = self.path_length
        metrics = {
            "success": float(success),
            "spl": spl(success, self.d0, length),
            "ne": d_final,
            "os": float(oracle_success(self.distances, c.success_radius)),
            "ndtw": score,
            "d_initial": self.d0,
            "path_length": length,
            "steps": float(self.steps),
            "collision": float(self.collided),
            # the goal in the first view / in view from the start spot at some heading
            "goal_first_view": float(self.goal_at_start[0]),
            "goal_from_start": float(self.goal_at_start[1]),
        }
        return metrics, terms
