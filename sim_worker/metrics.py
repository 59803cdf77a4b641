"""Per-episode navigation and tracking metrics, and their average over an evaluation.

Definitions follow Anderson et al. 2018, "On evaluation of embodied navigation agents"
(NE, OS, SR, SPL) and Ilharco et al. 2019, "General evaluation for instruction conditioned
navigation using dynamic time warping" (nDTW); the tracking metrics are those of EVT-Bench
as the paper's "Metrics" section names them (SR, TR, CR). Distances are in metres.

Offers:
    path_efficiency: ``l / max(p, l)``, the per-episode factor that SPL (and the reward's PL)
        use, with the start-at-goal convention documented there.
    spl: success weighted by path length, per episode.
    dtw, ndtw: dynamic time warping distance and its normalised similarity.
    path_length: summed segment length of a polyline.
    oracle_success: OS, whether any point along the path came within the success radius.
    navigation_error: NE, the final distance to the goal.
    tracking_rate: TR, the fraction of steps in which the target is tracked.
    collision_rate: CR, the fraction of episodes with a collision.
    aggregate: the mean of per-episode metric dicts, key by key, for eval tables.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "aggregate",
    "collision_rate",
    "dtw",
    "navigation_error",
    "ndtw",
    "oracle_success",
    "path_efficiency",
    "path_length",
    "spl",
    "tracking_rate",
]


def _distance(name: str, value: float) -> float:
    """Return ``value`` as a float, or raise unless it is finite and non-negative."""
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name}: expected a finite distance >= 0 (metres), got {value!r}")
    return value


def _flag(name: str, value: object) -> bool:
    """Return ``value`` as a bool, or raise unless it is a bool (or 0 / 1)."""
    if isinstance(value, (bool, np.bool_)) or (
        isinstance(value, (int, np.integer)) and value in (0, 1)
    ):
        return bool(value)
    raise ValueError(f"{name}: expected a bool, got {value!r}")


def _points(
    name: str, points: Sequence[Sequence[float]] | np.ndarray, *, min_len: int
) -> np.ndarray:
    """Return ``points`` as a float array [N, D] with D in (2, 3), finite, N >= min_len."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise ValueError(f"{name}: expected points of shape [N, 2] or [N, 3], got {arr.shape}")
    if arr.shape[0] < min_len:
        raise ValueError(f"{name}: expected at least {min_len} point(s), got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite coordinates, got {arr.tolist()!r}")
    return arr


def _flags(name: str, values: Sequence[bool] | np.ndarray) -> np.ndarray:
    """Return a non-empty 1-D sequence of bools (or 0 / 1) as a bool array."""
    arr = np.asarray(values)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name}: expected a non-empty 1-D sequence of bools, got {arr.shape}")
    if arr.dtype != np.bool_ and not np.all((arr == 0) | (arr == 1)):
        raise ValueError(f"{name}: expected bools (or 0 / 1), got {arr.tolist()!r}")
    return arr.astype(bool)


def path_efficiency(shortest: float, path_length: float) -> float:
    """Per-episode path-length efficiency ``l / max(p, l)`` in ``[0, 1]``.

    An episode whose start is already at the goal (``shortest == 0``) has no shortest path
    to compare against; we count it as efficient, 1.0, whatever the executed length. This
    also makes the otherwise undefined ``0 / 0`` (neither a shortest path nor motion) 1.0.

    Args:
        shortest: Geodesic shortest-path distance ``l`` (the reward's ``d_0``), metres.
        path_length: Length ``p`` of the executed path, metres.

    Returns:
        ``shortest / max(path_length, shortest)``, or 1.0 when ``shortest == 0``.

    Raises:
        ValueError: For a distance that is negative or not finite.
    """
    shortest = _distance("shortest", shortest)
    path_length = _distance("path_length", path_length)
    if shortest == 0.0:
        return 1.0
    return shortest / max(path_length, shortest)


def spl(success: bool, shortest: float, path_length: float) -> float:
    """Success weighted by path length of one episode, ``S l / max(p, l)``.

    SPL over a dataset is the mean of this value (:func:`aggregate`).

    Args:
        success: Whether the episode succeeded (``S``).
        shortest: Geodesic shortest-path distance ``l`` from start to goal, metres.
        path_length: Length ``p`` of the executed path, metres.

    Returns:
        0.0 on failure, else :func:`path_efficiency` (1.0 for a successful episode with
        ``shortest == 0``).

    Raises:
        ValueError: For a distance that is negative or not finite, or a non-bool success.
    """
    efficiency = path_efficiency(shortest, path_length)  # validates before the early return
    return efficiency if _flag("success", success) else 0.0


def path_length(points: Sequence[Sequence[float]] | np.ndarray) -> float:
    """Summed Euclidean length of the polyline through ``points`` [N, 2] or [N, 3], metres.

    Raises:
        ValueError: For a wrong shape or a non-finite coordinate. Zero or one point is 0.0.
    """
    pts = _points("points", points, min_len=0)  # [N, D]
    if len(pts) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))  # [N-1] -> scalar


def dtw(
    path: Sequence[Sequence[float]] | np.ndarray, reference: Sequence[Sequence[float]] | np.ndarray
) -> float:
    """Dynamic time warping distance between two point sequences, Euclidean point cost.

    The classic dynamic program ``D[i, j] = c(q_i, r_j) + min(D[i-1, j], D[i, j-1],
    D[i-1, j-1])`` with ``D[0, 0] = 0`` and infinity elsewhere on the borders, swept one
    anti-diagonal ``i + j = s`` at a time: every cell of a diagonal depends only on the two
    diagonals before it, so each diagonal is one vectorised numpy step (O(N M) work, N + M
    steps) and the result is exact, with no re-association of sums.

    Args:
        path: Executed path ``Q``, points [N, D] with D = 2 or 3.
        reference: Reference path ``R``, points [M, D].

    Returns:
        ``D[N, M]`` in metres.

    Raises:
        ValueError: For an empty path, a wrong shape, mismatched point dimensions or a
            non-finite coordinate.
    """
    q = _points("path", path, min_len=1)  # [N, D]
    r = _points("reference", reference, min_len=1)  # [M, D]
    if q.shape[1] != r.shape[1]:
        raise ValueError(
            f"path and reference: expected points of one dimension, got {q.shape} and {r.shape}"
        )
    n, m = len(q), len(r)
    cost = np.linalg.norm(q[:, None, :] - r[None, :, :], axis=-1)  # [N, M]
    acc = np.full((n + 1, m + 1), np.inf)  # [N+1, M+1], 1-indexed cells, row/col 0 the border
    acc[0, 0] = 0.0
    for s in range(2, n + m + 1):  # s = i + j over the 1-indexed cells
        i = np.arange(max(1, s - m), min(n, s - 1) + 1)  # [K] rows on this diagonal
        j = s - i  # [K]
        best = np.minimum(np.minimum(acc[i - 1, j], acc[i, j - 1]), acc[i - 1, j - 1])  # [K]
        acc[i, j] = cost[i - 1, j - 1] + best
    return float(acc[n, m])


def ndtw(
    path: Sequence[Sequence[float]] | np.ndarray,
    reference: Sequence[Sequence[float]] | np.ndarray,
    threshold: float = 3.0,
) -> float:
    """Normalised dynamic time warping, ``exp(-DTW(Q, R) / (|R| d_th))`` (Ilharco et al. 2019).

    Args:
        path: Executed path ``Q``, points [N, 2] (or [N, 3]).
        reference: Reference path ``R``, points [M, 2] (or [M, 3]); ``|R| = M``.
        threshold: Success distance ``d_th`` in metres (3.0 for R2R / VLN-CE).

    Returns:
        A similarity in ``(0, 1]``, 1.0 exactly when the paths coincide point for point.

    Raises:
        ValueError: As :func:`dtw`, or for a threshold that is not a finite value > 0.
    """
    threshold = float(threshold)
    if not math.isfinite(threshold) or threshold <= 0:
        raise ValueError(f"threshold: expected a finite value > 0 (metres), got {threshold!r}")
    distance = dtw(path, reference)
    return math.exp(-distance / (len(np.asarray(reference)) * threshold))


def oracle_success(goal_distances: Sequence[float] | np.ndarray, radius: float) -> bool:
    """Oracle success (OS): whether the agent was ever within ``radius`` of the goal.

    Args:
        goal_distances: Distance to the goal at each pose along the path (geodesic where the
            simulator has it), metres, one per pose; at least one.
        radius: Success radius, metres.

    Returns:
        True when ``min(goal_distances) <= radius``.

    Raises:
        ValueError: For an empty sequence, or a negative or non-finite distance or radius.
    """
    radius = _distance("radius", radius)
    d = np.asarray(goal_distances, dtype=np.float64)
    if d.ndim != 1 or d.size == 0:
        raise ValueError(f"goal_distances: expected a non-empty 1-D sequence, got {d.shape}")
    bad = ~np.isfinite(d) | (d < 0)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise ValueError(
            f"goal_distances[{k}]: expected a finite distance >= 0, got {float(d[k])!r}"
        )
    return bool(np.min(d) <= radius)


def navigation_error(d_final: float) -> float:
    """Navigation error (NE): the distance from the final pose to the goal, metres.

    Raises:
        ValueError: For a distance that is negative or not finite.
    """
    return _distance("d_final", d_final)


def tracking_rate(tracked: Sequence[bool] | np.ndarray) -> float:
    """Tracking rate (TR): the fraction of an episode's steps in which the target is tracked.

    Args:
        tracked: One bool per decision step; at least one step.

    Raises:
        ValueError: For an empty sequence or a value that is not a bool (or 0 / 1).
    """
    return float(np.mean(_flags("tracked", tracked)))


def collision_rate(collided_episodes: Sequence[bool] | np.ndarray) -> float:
    """Collision rate (CR): the fraction of episodes in which the agent collided.

    Args:
        collided_episodes: One bool per episode; at least one episode.

    Raises:
        ValueError: For an empty sequence or a value that is not a bool (or 0 / 1).
    """
    return float(np.mean(_flags("collided_episodes", collided_episodes)))


def aggregate(records: list[dict[str, float]]) -> dict[str, float]:
    """Average per-episode metric dicts key by key, for eval tables.

    Episodes may report different keys (a VLN episode has nDTW, an EVT one TR); each key is
    averaged over the episodes that have it. Bools count as 0 / 1, so SR is the mean of
    per-episode ``success``.

    Args:
        records: One dict per episode, metric name -> value.

    Returns:
        Metric name -> mean, keys in order of first appearance; empty for no records.

    Raises:
        ValueError: For a value that is not a finite number, naming the record and key.
    """
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    for idx, record in enumerate(records):
        for key, value in record.items():
            number = float(value)
            if not math.isfinite(number):
                raise ValueError(
                    f"records[{idx}][{key!r}]: expected a finite number, got {value!r}"
                )
            sums[key] = sums.get(key, 0.0) + number
            counts[key] = counts.get(key, 0) + 1
    return {key: sums[key] / counts[key] for key in sums}
