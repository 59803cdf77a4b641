"""Geodesic goal fields around furniture, cached on the resident scene's grid.

``d(x)`` is the geodesic distance from ``x`` to the nearest footprint of a set of objects:
navigable cells within ``reach`` of a footprint are sources, each starting at its Euclidean
distance to the footprint. Fields are keyed by the object uids and the reach, so they are
computed once per scene.

Offers:
    footprint_distance, object_field, object_point.
"""

from __future__ import annotations

import numpy as np

from sim_worker.navmesh import NavGrid
from sim_worker.scenes import ObjectInstance

__all__ = ["footprint_distance", "object_field", "object_point"]


def footprint_distance(obj: ObjectInstance, xy: np.ndarray) -> np.ndarray:
    """Euclidean distance (m) from points ``[..., 2]`` to an object's footprint (0 inside)."""
    xy = np.asarray(xy, dtype=np.float64)
    dx, dy = xy[..., 0] - obj.pos[0], xy[..., 1] - obj.pos[1]
    if obj.shape == "cylinder":
        return np.maximum(np.hypot(dx, dy) - obj.size[0] / 2, 0.0)
    ex = np.maximum(np.abs(dx) - obj.size[0] / 2, 0.0)
    ey = np.maximum(np.abs(dy) - obj.size[1] / 2, 0.0)
    return np.hypot(ex, ey)


def object_field(grid: NavGrid, objects: list[ObjectInstance], reach: float) -> np.ndarray:
    """Geodesic distance to the nearest of ``objects``' footprints (cached per uids + reach)."""
    key = f"objs:{reach:.2f}:" + ",".join(sorted(o.uid for o in objects))
    if key in grid._fields:  # noqa: SLF001  (the grid's own cache)
        return grid._fields[key]
    cells = np.argwhere(grid.free)
    xy = grid.to_world(cells)
    dist = np.min([footprint_distance(o, xy) for o in objects], axis=0)
    near = dist <= reach
    return grid.distance_field(key, cells[near], dist[near])


def object_point(obj: ObjectInstance) -> np.ndarray:
    """World point used for the object's pointing label: the centre at 60% of its height."""
    return np.array([obj.pos[0], obj.pos[1], 0.6 * obj.size[2]])
