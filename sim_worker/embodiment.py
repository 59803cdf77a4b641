"""Embodiments, camera randomisation and the shared trajectory follower.

Two built-in bases with different speed limits and cameras: a differential-drive wheeled
base (no lateral motion) and a holonomic legged-like base. The paper's camera randomisation
samples the field of view, camera height and pitch per episode. One :class:`TrajectoryFollower`
turns the 10 decoded SE(2) waypoints of a decision into body velocity commands for either
base: a time-indexed reference (waypoint ``k`` due at ``k dt``) tracked with feed-forward plus
feedback (Kanayama's unicycle law for the wheeled base, a proportional law for the holonomic
one), clipped to the embodiment's limits.

Offers:
    Embodiment, EMBODIMENTS, CameraPose, sample_camera, TrajectoryFollower, wrap_angle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "EMBODIMENTS",
    "CameraPose",
    "Embodiment",
    "TrajectoryFollower",
    "sample_camera",
    "wrap_angle",
]


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Embodiment:
    """A robot base.

    Attributes:
        name: ``"wheeled"`` or ``"legged"``.
        holonomic: Whether the base can move sideways.
        radius: Collision radius (m).
        v_max: Forward speed limit (m/s).
        v_lat_max: Lateral speed limit (m/s), 0 for a differential drive.
        w_max: Yaw-rate limit (rad/s).
        cam_height: Default camera height above the floor (m).
        cam_fovy: Default vertical field of view (deg).
        color: Body RGBA.
    """

    name: str
    holonomic: bool
    radius: float
    v_max: float
    v_lat_max: float
    w_max: float
    cam_height: float
    cam_fovy: float
    color: tuple[float, float, float, float]


EMBODIMENTS = {
    "wheeled": Embodiment("wheeled", False, 0.22, 1.0, 0.0, 1.5, 0.8, 100.0, (0.2, 0.3, 0.8, 1)),
    "legged": Embodiment("legged", True, 0.25, 0.8, 0.5, 1.2, 1.2, 115.0, (0.8, 0.5, 0.1, 1)),
}


@dataclass(frozen=True)
class CameraPose:
    """Egocentric camera: vertical FOV (deg), height above the floor (m), pitch (deg, + up)."""

    fovy: float
    height: float
    pitch: float


def sample_camera(
    rng: np.random.Generator | None,
    embodiment: Embodiment,
    fov_range: tuple[float, float] = (90.0, 130.0),  # deg
    height_range: tuple[float, float] = (0.5, 1.5),  # m
    pitch_range: tuple[float, float] = (-15.0, 15.0),  # deg
) -> CameraPose:
    """The paper's camera randomisation; ``rng=None`` gives the embodiment's default camera."""
    if rng is None:
        return CameraPose(embodiment.cam_fovy, embodiment.cam_height, 0.0)
    return CameraPose(
        float(rng.uniform(*fov_range)),
        float(rng.uniform(*height_range)),
        float(rng.uniform(*pitch_range)),
    )


class TrajectoryFollower:
    """Tracks a time-indexed SE(2) reference with any embodiment.

    Args:
        embodiment: Limits and kinematics.
        dt: Seconds between consecutive waypoints.
        gains: ``(k_x, k_y, k_theta)`` feedback gains (1/s, 1/m^2-ish, 1/s).
    """

    def __init__(
        self,
        embodiment: Embodiment,
        dt: float = 0.2,
        gains: tuple[float, float, float] = (2.0, 6.0, 3.0),
    ) -> None:
        self.emb = embodiment
        self.dt = dt
        self.kx, self.ky, self.kth = gains
        self._ref = np.zeros((1, 3))
        self._start = np.zeros(3)

    def start(self, pose: np.ndarray, waypoints: np.ndarray) -> None:
        """Begin a decision at world ``pose (x, y, theta)``; ``waypoints [T, 3]`` in its frame."""
        c, s = np.cos(pose[2]), np.sin(pose[2])
        world = np.empty((len(waypoints) + 1, 3))
        world[0] = pose
        world[1:, 0] = pose[0] + c * waypoints[:, 0] - s * waypoints[:, 1]
        world[1:, 1] = pose[1] + s * waypoints[:, 0] + c * waypoints[:, 1]
        world[1:, 2] = pose[2] + waypoints[:, 2]
        self._ref = world  # [T + 1, 3] reference poses at t = 0, dt, ..., T dt

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference pose and its velocity (world frame) at time ``t`` into the decision."""
        k = min(int(t / self.dt), len(self._ref) - 2)
        frac = min(max(t / self.dt - k, 0.0), 1.0)
        a, b = self._ref[k], self._ref[k + 1]
        pose = a + frac * (b - a)
        vel = (b - a) / self.dt
        if t >= (len(self._ref) - 1) * self.dt:
            pose, vel = self._ref[-1], np.zeros(3)
        return pose, vel

    def command(self, pose: np.ndarray, t: float) -> np.ndarray:
        """World-frame velocity command ``(vx, vy, w)`` at time ``t`` from the current pose."""
        ref, ref_vel = self.reference(t)
        th = pose[2]
        c, s = np.cos(th), np.sin(th)
        ex_w, ey_w = ref[0] - pose[0], ref[1] - pose[1]
        ex, ey = c * ex_w + s * ey_w, -s * ex_w + c * ey_w  # error in the body frame
        eth = float(wrap_angle(ref[2] - th))
        e = self.emb
        if e.holonomic:
            vb = np.array([c * ref_vel[0] + s * ref_vel[1], -s * ref_vel[0] + c * ref_vel[1]])
            v = np.clip(vb[0] + self.kx * ex, -0.3 * e.v_max, e.v_max)
            vy = np.clip(vb[1] + self.kx * ey, -e.v_lat_max, e.v_lat_max)
            w = np.clip(ref_vel[2] + self.kth * eth, -e.w_max, e.w_max)
        else:
            v_r = np.hypot(ref_vel[0], ref_vel[1]) * np.sign(
                c * ref_vel[0] + s * ref_vel[1] + 1e-12
            )
            v = np.clip(v_r * np.cos(eth) + self.kx * ex, -0.3 * e.v_max, e.v_max)
            w = np.clip(
                ref_vel[2]
                + v_r * (self.ky * ey + self.kth * np.sin(eth))
                + self.kth * eth * (abs(v_r) < 1e-3),
                -e.w_max,
                e.w_max,
            )
            vy = 0.0
        return np.array([c * v - s * vy, s * v + c * vy, w])
