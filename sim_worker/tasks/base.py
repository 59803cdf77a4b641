"""What every navigation task shares: episode bookkeeping, events, the oracle's pointing labels.

A task owns the goal semantics of an episode (sampling, success, metrics, terminal reward)
and drives the resident simulator, which owns physics and pixels. Subclasses implement
``_sample``, ``_oracle_chunk``, ``_object_point``, ``_after_step`` and ``_finish``.

Call sequence (what the Gymnasium env and the worker do)::

    task = ObjectNavTask(sim, cfg, vocab)
    instruction = task.reset(seed)           # the scene must be resident already
    while True:
        frame = sim.render()
        chunk, pointing = task.oracle()     # expert label for this state (optional)
        report = task.step(waypoints, stop)  # one decision
        if report.terminated or report.truncated:
            break
    report.info["metrics"], report.info["reward_terms"]

Offers:
    NavTask (base class), StepReport, events_of.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from rl_service.config import NavrlConfig
from rl_service.net.messages import (
    EVENT_COLLISION,
    EVENT_LARGE_TURN,
    EVENT_NAMES,
    EVENT_STOP,
    EVENT_STUCK,
)
from rl_service.tokens.pointing import project_points
from rl_service.tokens.vocab import Vocabulary
from sim_worker.embodiment import sample_camera
from sim_worker.oracle import OracleChunk, Pointing, pointing_labels
from sim_worker.rewards import RewardTerms
from sim_worker.simulator import ExecOutcome, MujocoSceneSimulator

__all__ = ["LARGE_TURN", "NavTask", "StepReport", "events_of"]

LARGE_TURN = np.pi / 4  # rad, executed or commanded heading change that counts as a large turn
STUCK_MOVED = 0.05  # m: moved less than this ...
STUCK_COMMANDED = 0.2  # m: ... while the executed part of the plan asked for more
GOAL_HEADINGS = 12  # headings (30 deg apart) at which the start spot is checked for the goal


def events_of(outcome: ExecOutcome, commanded: np.ndarray, stop: bool) -> int:
    """Event bitmask of one decision (see ``rl_service.net.messages.EVENT_*``).

    Args:
        outcome: What the simulator did.
        commanded: ``[n, 3]`` the executed part of the plan (robot frame waypoints).
        stop: The policy emitted stop.
    """
    bits = EVENT_STOP if stop else 0
    if outcome.collision:
        bits |= EVENT_COLLISION
    asked = float(np.hypot(*commanded[-1, :2])) if len(commanded) else 0.0
    if not stop and asked > STUCK_COMMANDED and outcome.moved < STUCK_MOVED:
        bits |= EVENT_STUCK
    turned = abs(outcome.turned)
    if len(commanded):
        turned = max(turned, abs(float(commanded[-1, 2])))
    if turned >= LARGE_TURN:
        bits |= EVENT_LARGE_TURN
    return bits


@dataclass
class StepReport:
    """Result of one decision.

    Attributes:
        events: Event bitmask.
        terminated: The episode ended by the task's own rule (stop, success, loss, ...).
        truncated: The decision budget ran out (VLN / ObjectNav timeout).
        reward: The terminal reward on the last decision, 0 before.
        info: Events by name, and at the end ``metrics`` and ``reward_terms``.
    """

    events: int
    terminated: bool
    truncated: bool
    reward: float
    info: dict[str, Any] = field(default_factory=dict)


class NavTask:
    """Base of the three task families.

    Args:
        sim: The resident-scene simulator (scene loaded before ``reset``).
        cfg: Config: rewards, budget (``sim.max_steps``), camera randomisation.
        vocab: Pointing grid for the oracle's labels.
        randomize_camera: Sample the camera per episode (the paper's randomisation); None:
            ``cfg.sim.randomize_camera``. The camera is drawn from the episode's generator
            either way, so the draws after it (start, goal, route) are the same with and
            without the randomisation (a sampling step that looks through the camera, such
            as VLN's start headings, may still choose differently).
    """

    name: ClassVar[str] = "base"

    def __init__(
        self,
        sim: MujocoSceneSimulator,
        cfg: NavrlConfig,
        vocab: Vocabulary,
        randomize_camera: bool | None = None,
    ) -> None:
        self.sim, self.cfg, self.vocab = sim, cfg, vocab
        if randomize_camera is None:
            randomize_camera = cfg.sim.randomize_camera
        self.randomize_camera = bool(randomize_camera)
        self.rng = np.random.default_rng(0)
        self.instruction = ""
        self.steps = 0
        self.path: list[np.ndarray] = []
        self.collided = False
        self.stopped = False
        self.done = False
        self.seed = 0
        self.goal_at_start = (False, False)  # goal in the first view / from the start spot

    # --- episode -------------------------------------------------------------------------

    def reset(self, seed: int) -> str:
        """Start the episode of ``seed`` in the resident scene; returns the instruction."""
        self.seed = int(seed)
        self.rng = np.random.default_rng(
            [self.seed, _stable(self.sim.spec.scene_id), _stable(self.name)]
        )
        s = self.cfg.sim
        body = self.sim.embodiment
        drawn = sample_camera(self.rng, body, s.fov_range, s.height_range, s.pitch_range)
        self.sim.set_camera(drawn if self.randomize_camera else sample_camera(None, body))
        self.steps = 0
        self.collided = self.stopped = self.done = False
        pose = self._sample()
        self.sim.set_pose(pose)
        self.path = [pose[:2].copy()]
        self.goal_at_start = self.goal_visibility() if self.uses_stop else (False, False)
        return self.instruction

    def goal_in_view(self) -> bool:
        """Whether the goal point is inside the current view and not occluded."""
        point, geoms = self._object_point()
        if point is None or not self.sim.line_of_sight(point, geoms):
            return False
        pos, xmat, fovy = self.sim.camera_params()
        _, vis = project_points(point, pos, xmat, fovy, self.sim.width, self.sim.height)
        return bool(vis[0])

    def goal_visibility(self, headings: int = GOAL_HEADINGS) -> tuple[bool, bool]:
        """``(in the current view, in view from this spot at some heading)`` for the goal.

        The second looks from the robot's position at ``headings`` evenly spaced headings (the
        robot is turned and put back; nothing else of the episode changes). An episode whose
        goal cannot be seen from its start spot needs exploration, which an expert that reads
        the goal off the map never shows (see ``navrl eval``'s visible / hidden split).
        """
        if self.goal_in_view():
            return True, True
        pose = self.sim.pose()
        seen = False
        for k in range(1, headings):
            self.sim.set_pose(np.array([pose[0], pose[1], pose[2] + 2 * np.pi * k / headings]))
            if self.goal_in_view():
                seen = True
                break
        self.sim.set_pose(pose)
        return False, seen

    def step(self, waypoints: np.ndarray, stop: bool) -> StepReport:
        """Execute one decision: ``waypoints [T, 3]`` in the robot frame, or a stop."""
        if self.done:
            raise RuntimeError("episode is over: call reset(seed) first")
        waypoints = np.asarray(waypoints, dtype=np.float64)
        if waypoints.ndim != 2 or waypoints.shape[1] != 3 or not np.isfinite(waypoints).all():
            raise ValueError(f"waypoints: expected finite [T, 3], got shape {waypoints.shape}")
        self.stopped = bool(stop) and self.uses_stop
        plan = np.zeros_like(waypoints) if stop else waypoints
        outcome = self.sim.execute(plan, on_control=self._on_control)
        self.steps += 1
        self.path.extend(outcome.path[1:])
        self.collided |= outcome.collision
        n_exec = max(1, int(round(self.sim.decision_period / self.sim.dt)))
        events = events_of(outcome, plan[:n_exec], bool(stop))
        terminated, truncated = self._after_step(outcome, plan, bool(stop))
        if not (terminated or truncated) and self.steps >= self.cfg.sim.max_steps:
            truncated = True
        info: dict[str, Any] = {
            "events": {n: bool(events & b) for b, n in EVENT_NAMES.items()},
            "step": self.steps,
        }
        reward = 0.0
        if terminated or truncated:
            self.done = True
            metrics, terms = self._finish(truncated)
            info["metrics"], info["reward_terms"] = metrics, terms.as_info()
            reward = terms.total
        return StepReport(events, terminated, truncated, reward, info)

    def oracle(self) -> tuple[OracleChunk, Pointing]:
        """The expert's chunk and pointing labels for the current state."""
        chunk = self._oracle_chunk()
        point, geoms = self._object_point()
        visible = point is not None and self.sim.line_of_sight(point, geoms)
        labels = pointing_labels(
            self.vocab,
            chunk,
            self.sim.pose(),
            self.sim.camera_params(),
            (self.sim.width, self.sim.height),
            point,
            visible,
        )
        return chunk, labels

    @property
    def path_length(self) -> float:
        """Length of the executed path so far (m)."""
        pts = np.asarray(self.path)
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0

    # --- hooks ---------------------------------------------------------------------------

    uses_stop: ClassVar[bool] = True  # tracking has no terminating stop

    def _sample(self) -> np.ndarray:
        """Sample the episode from ``self.rng``; set ``self.instruction``; return the start pose."""
        raise NotImplementedError

    def _oracle_chunk(self) -> OracleChunk:
        raise NotImplementedError

    def _object_point(self) -> tuple[np.ndarray | None, set[int] | None]:
        """World point of the goal object / location / target and its geom ids (or None)."""
        raise NotImplementedError

    def _on_control(self, t: float) -> None:
        """Called by the simulator at every follower update (tracking moves people)."""

    def _after_step(self, outcome: ExecOutcome, plan: np.ndarray, stop: bool) -> tuple[bool, bool]:
        """``(terminated, truncated)`` after a decision."""
        raise NotImplementedError

    def _finish(self, truncated: bool) -> tuple[dict[str, float], RewardTerms]:
        """Metrics and terminal reward of the finished episode."""
        raise NotImplementedError


def _stable(text: str) -> int:
    """A process-independent 32-bit hash of a string (Python's hash() is salted)."""
    import zlib

    return zlib.crc32(text.encode())
