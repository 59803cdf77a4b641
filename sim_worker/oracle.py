"""The expert: feasible 10-waypoint chunks along geodesic shortest paths, and pointing labels.

``follow_path`` rolls a pure-pursuit unicycle along a world polyline for the chunk's
``T`` steps (turn rate and speed within the embodiment's limits, slowing into the end of the
path), so every expert chunk is executable by the shared follower and is exactly the kind of
motion the RVQ tokenizer encodes. A heading error above ``TURN_IN_PLACE`` gives an in-place
turn instead. ``pointing_labels`` projects the affordance point (the chunk's landing point on
the floor) and the object point (goal object, goal location or target person) into the
camera and maps them to grid indices, or to the reserved turn / stop / not-visible indices.

Offers:
    OracleChunk, follow_path, turn_chunk, zero_chunk, pointing_labels, Pointing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rl_service.tokens.pointing import grid_index, project_points
from rl_service.tokens.rvq import integrate_se2
from rl_service.tokens.vocab import Vocabulary
from sim_worker.embodiment import Embodiment, wrap_angle

__all__ = ["OracleChunk", "Pointing", "follow_path", "pointing_labels", "turn_chunk", "zero_chunk"]

TURN_IN_PLACE = np.radians(70.0)  # heading error that makes the expert turn on the spot
LOOKAHEAD = 0.6  # m


@dataclass(frozen=True)
class OracleChunk:
    """An expert decision.

    Attributes:
        z: ``[T, 3]`` relative motions (the RVQ tokenizer's input).
        waypoints: ``[T, 3]`` the same chunk integrated, in the robot frame.
        stop: The expert stops here.
        turn: The chunk is an in-place turn.
    """

    z: np.ndarray
    waypoints: np.ndarray
    stop: bool = False
    turn: bool = False


def zero_chunk(horizon: int = 10, stop: bool = False) -> OracleChunk:
    """Hold still (a stop, or tracking's "wait")."""
    z = np.zeros((horizon, 3))
    return OracleChunk(z, integrate_se2(z), stop=stop)


def turn_chunk(angle: float, emb: Embodiment, dt: float, horizon: int = 10) -> OracleChunk:
    """Turn on the spot by ``angle`` (rad), as fast as the embodiment allows (80% of w_max)."""
    step = 0.8 * emb.w_max * dt
    remaining = float(angle)
    z = np.zeros((horizon, 3))
    for k in range(horizon):
        z[k, 2] = np.clip(remaining, -step, step)
        remaining -= z[k, 2]
    return OracleChunk(z, integrate_se2(z), turn=True)


def _arc(path: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])


def _point_at(path: np.ndarray, arc: np.ndarray, s: float) -> np.ndarray:
    s = float(np.clip(s, 0.0, arc[-1]))
    i = int(np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(path) - 2))
    seg = arc[i + 1] - arc[i]
    frac = 0.0 if seg <= 1e-12 else (s - arc[i]) / seg
    return path[i] + frac * (path[i + 1] - path[i])


def _project(path: np.ndarray, arc: np.ndarray, p: np.ndarray) -> float:
    """Arc length of the point of the polyline closest to ``p``."""
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0.0, 1.0)
    d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
    i = int(d.argmin())
    return float(arc[i] + t[i] * np.linalg.norm(ab[i]))


def follow_path(
    pose: np.ndarray,
    path: np.ndarray,
    emb: Embodiment,
    dt: float,
    horizon: int = 10,
    speed: float | None = None,
) -> OracleChunk:
    """Pure-pursuit chunk along a world polyline ``[P, 2]`` from ``pose (x, y, theta)``.

    Args:
        pose: Current world pose.
        path: Polyline to follow; its last point is where the chunk comes to rest.
        emb: Speed and turn-rate limits.
        dt: Seconds per waypoint.
        horizon: Waypoints per chunk.
        speed: Cruise speed (m/s), default 80% of ``emb.v_max``.

    Returns:
        The chunk (an in-place turn when the path starts behind the robot).
    """
    v_nom = 0.8 * emb.v_max if speed is None else speed
    if len(path) < 2 or _arc(path)[-1] < 1e-3:
        return zero_chunk(horizon)
    arc = _arc(path)
    s = _project(path, arc, pose[:2])
    target = _point_at(path, arc, s + LOOKAHEAD)
    heading_err = float(wrap_angle(np.arctan2(*(target - pose[:2])[::-1]) - pose[2]))
    if abs(heading_err) > TURN_IN_PLACE:
        return turn_chunk(heading_err, emb, dt, horizon)
    x, y, th = (float(v) for v in pose)
    w_lim = 0.8 * emb.w_max
    z = np.zeros((horizon, 3))
    for k in range(horizon):
        s = _project(path, arc, np.array([x, y]))
        remaining = arc[-1] - s
        target = _point_at(path, arc, s + LOOKAHEAD)
        err = float(wrap_angle(np.arctan2(target[1] - y, target[0] - x) - th))
        w = float(np.clip(2.5 * err, -w_lim, w_lim))
        v = min(v_nom, remaining / dt) * max(0.0, np.cos(err)) ** 2
        if remaining < 0.02:
            v, w = 0.0, 0.0
        dth = w * dt
        # exact arc of a unicycle over dt, in the robot frame at the step's start
        if abs(dth) < 1e-9:
            dx, dy = v * dt, 0.0
        else:
            dx, dy = v / w * np.sin(dth), v / w * (1 - np.cos(dth))
        z[k] = (dx, dy, dth)
        x, y = x + np.cos(th) * dx - np.sin(th) * dy, y + np.sin(th) * dx + np.cos(th) * dy
        th = th + dth
    return OracleChunk(z, integrate_se2(z))


@dataclass(frozen=True)
class Pointing:
    """Pointing labels of one decision: indices in the apos / opos families and the points.

    ``apos_uv`` / ``opos_uv`` are None where the index is a reserved one.
    """

    apos: int
    opos: int
    apos_uv: tuple[float, float] | None
    opos_uv: tuple[float, float] | None


def pointing_labels(
    vocab: Vocabulary,
    chunk: OracleChunk,
    pose: np.ndarray,
    camera: tuple[np.ndarray, np.ndarray, float],
    size: tuple[int, int],
    object_point: np.ndarray | None,
    object_visible: bool,
) -> Pointing:
    """Project the affordance and object points into the current view.

    Args:
        vocab: Grid size and reserved indices.
        chunk: The expert chunk of this decision.
        pose: Robot world pose.
        camera: ``(cam_pos, cam_xmat, fovy_deg)``.
        size: Image ``(width, height)`` (px).
        object_point: World point of the goal object / location / person, or None.
        object_visible: Whether a ray from the camera reaches it (occlusion test done by the
            simulator).

    Returns:
        The labels: apos is the stop index when the expert stops, the turn index for an
        in-place turn or a landing point outside the view; opos is the not-visible index when
        the object point is occluded or outside the view.
    """
    pos, xmat, fovy = camera
    width, height = size
    if chunk.stop:
        apos, apos_uv = vocab.reserved("stop"), None
    else:
        wp = chunk.waypoints[-1]
        if chunk.turn or np.hypot(wp[0], wp[1]) < 0.1:
            apos, apos_uv = vocab.reserved("turn"), None
        else:
            c, s = np.cos(pose[2]), np.sin(pose[2])
            land = np.array([pose[0] + c * wp[0] - s * wp[1], pose[1] + s * wp[0] + c * wp[1], 0.0])
            uv, vis = project_points(land, pos, xmat, fovy, width, height)
            if vis[0]:
                apos_uv = (float(uv[0, 0]), float(uv[0, 1]))
                apos = int(grid_index(*apos_uv, vocab.grid_rows, vocab.grid_cols))
            else:
                apos, apos_uv = vocab.reserved("turn"), None
    opos, opos_uv = vocab.reserved("nv"), None
    if object_point is not None and object_visible:
        uv, vis = project_points(object_point, pos, xmat, fovy, width, height)
        if vis[0]:
            opos_uv = (float(uv[0, 0]), float(uv[0, 1]))
            opos = int(grid_index(*opos_uv, vocab.grid_rows, vocab.grid_cols))
    return Pointing(apos, opos, apos_uv, opos_uv)
