"""A person walking a polyline route at constant speed (kinematic, for tracking episodes)."""

from __future__ import annotations

import numpy as np

__all__ = ["Walker"]


class Walker:
    """Walks ``route [P, 2]`` at ``speed`` (m/s), starting ``offset`` metres along it."""

    def __init__(self, route: np.ndarray, speed: float, offset: float) -> None:
        self.route = np.asarray(route, dtype=np.float64)
        seg = np.linalg.norm(np.diff(self.route, axis=0), axis=1)
        self.arc = np.concatenate([[0.0], np.cumsum(seg)])
        self.speed = speed
        self.offset = min(offset, float(self.arc[-1]))
        self.walked = 0.0  # s of walking done, for walkers that pause (distractors yield)

    @property
    def finish_time(self) -> float:
        """Time (s) at which the walker reaches the end of its route."""
        return (float(self.arc[-1]) - self.offset) / self.speed if self.speed > 0 else 0.0

    def progress(self, t: float) -> float:
        """Arc length walked at time ``t`` (s), clamped to the route's end."""
        return float(min(self.offset + self.speed * t, self.arc[-1]))

    def position(self, t: float) -> np.ndarray:
        """World ``(x, y)`` at time ``t``."""
        s = self.progress(t)
        return np.array(
            [np.interp(s, self.arc, self.route[:, 0]), np.interp(s, self.arc, self.route[:, 1])]
        )

    def heading(self, t: float) -> float:
        """Walking direction (rad) at time ``t``."""
        s = self.progress(t)
        i = int(np.clip(np.searchsorted(self.arc, s, side="right") - 1, 0, len(self.route) - 2))
        d = self.route[i + 1] - self.route[i]
        return float(np.arctan2(d[1], d[0]))
