"""Occupancy grid, geodesic distance fields and shortest paths of a scene (2D, metres).

Built once per resident scene: the grid marks walls and furniture footprints, inflated by the
robot radius for planning; the free cells reachable from the largest open area form the
navigable set. Geodesic distance fields (8-connected, exact step costs 1 and sqrt 2 cells)
are computed by vectorised relaxation and cached per goal key, so an episode of a goal already
seen costs nothing.

Offers:
    NavGrid: ``from_scene``, world <-> cell conversion, ``is_free``, ``line_of_sight``,
        ``distance_field(key, sources)``, ``shortest_path(field, start)``, ``sample_free``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sim_worker.scenes import SceneSpec

__all__ = ["NavGrid"]

_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


def _shift(a: np.ndarray, dy: int, dx: int, fill: float) -> np.ndarray:
    """``out[y, x] = a[y - dy, x - dx]`` (values move by (dy, dx)); borders take ``fill``."""
    out = np.full_like(a, fill)
    h, w = a.shape
    out[max(dy, 0) : h + min(dy, 0), max(dx, 0) : w + min(dx, 0)] = a[
        max(-dy, 0) : h + min(-dy, 0), max(-dx, 0) : w + min(-dx, 0)
    ]
    return out


class NavGrid:
    """Occupancy grid of one scene with cached geodesic fields.

    Attributes:
        res: Cell size (m).
        origin: World ``(x, y)`` of cell (0, 0)'s corner (m).
        occupied: ``[H, W]`` bool, true where a wall or furniture footprint lies.
        free: ``[H, W]`` bool, navigable cells (inflated by the robot radius, connected).
    """

    def __init__(
        self, occupied: np.ndarray, res: float, origin: tuple[float, float], robot_radius: float
    ) -> None:
        self.res = res
        self.origin = origin
        self.occupied = occupied
        self.robot_radius = robot_radius
        inflated = occupied.copy()
        r = int(np.ceil(robot_radius / res))
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                if dy * dy + dx * dx <= r * r:
                    inflated |= _shift(occupied, dy, dx, False)
        open_ = ~inflated
        self.free = self._largest_component(open_)
        self._fields: dict[str, np.ndarray] = {}

    @classmethod
    def from_scene(cls, spec: SceneSpec, res: float = 0.1, robot_radius: float = 0.25) -> NavGrid:
        """Rasterise a scene's walls and furniture."""
        pad = 0.3
        origin = (-pad, -pad)
        shape = (
            int(np.ceil((spec.depth + 2 * pad) / res)),
            int(np.ceil((spec.width + 2 * pad) / res)),
        )
        occ = np.zeros(shape, dtype=bool)
        ys = origin[1] + (np.arange(shape[0]) + 0.5) * res
        xs = origin[0] + (np.arange(shape[1]) + 0.5) * res
        gx, gy = np.meshgrid(xs, ys)
        for x0, y0, x1, y1 in spec.walls:
            occ |= (gx >= x0) & (gx <= x1) & (gy >= y0) & (gy <= y1)
        for obj in spec.objects:
            (x, y), (sx, sy, _) = obj.pos, obj.size
            if obj.shape == "cylinder":
                occ |= (gx - x) ** 2 + (gy - y) ** 2 <= (sx / 2) ** 2
            else:
                occ |= (np.abs(gx - x) <= sx / 2) & (np.abs(gy - y) <= sy / 2)
        occ |= (gx < 0) | (gy < 0) | (gx > spec.width) | (gy > spec.depth)
        return cls(occ, res, origin, robot_radius)

    # --- geometry ---------------------------------------------------------------------

    def to_cell(self, xy: np.ndarray) -> np.ndarray:
        """World points ``[..., 2]`` -> integer cells ``[..., 2]`` as (row, col), clipped."""
        xy = np.asarray(xy, dtype=np.float64)
        col = np.floor((xy[..., 0] - self.origin[0]) / self.res).astype(np.int64)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.res).astype(np.int64)
        h, w = self.free.shape
        return np.stack([np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)], axis=-1)

    def to_world(self, cells: np.ndarray) -> np.ndarray:
        """Cell centres ``[..., 2]`` (row, col) -> world ``(x, y)``."""
        cells = np.asarray(cells)
        x = self.origin[0] + (cells[..., 1] + 0.5) * self.res
        y = self.origin[1] + (cells[..., 0] + 0.5) * self.res
        return np.stack([x, y], axis=-1)

    def is_free(self, xy: np.ndarray) -> np.ndarray | bool:
        """Whether world point(s) lie on navigable cells."""
        cell = self.to_cell(xy)
        return self.free[cell[..., 0], cell[..., 1]]

    def line_of_sight(self, a: np.ndarray, b: np.ndarray, step: float = 0.05) -> bool:
        """Whether the straight segment a -> b stays on navigable cells."""
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        n = max(2, int(np.linalg.norm(b - a) / step) + 1)
        pts = a[None] + np.linspace(0.0, 1.0, n)[:, None] * (b - a)[None]
        return bool(np.all(self.is_free(pts)))

    def sample_free(
        self,
        rng: np.random.Generator,
        count: int = 1,
        accept: Callable[[np.ndarray], bool] | None = None,
    ) -> np.ndarray:
        """Uniform navigable points ``[count, 2]`` (cell centres jittered inside the cell)."""
        cells = np.argwhere(self.free)
        out = []
        for _ in range(1000 * count):
            if len(out) == count:
                break
            c = cells[rng.integers(len(cells))]
            p = self.to_world(c) + rng.uniform(-0.3, 0.3, size=2) * self.res
            if self.is_free(p) and (accept is None or accept(p)):
                out.append(p)
        if len(out) < count:
            raise RuntimeError(f"could not sample {count} free points satisfying the constraint")
        return np.asarray(out)

    # --- fields and paths ---------------------------------------------------------------

    def distance_field(
        self, key: str, sources: np.ndarray, offsets: np.ndarray | None = None
    ) -> np.ndarray:
        """Geodesic distance (m) from every navigable cell to the nearest source, cached by key.

        Args:
            key: Cache key (e.g. ``"obj:chair_2"``); the same key returns the cached field.
            sources: ``[S, 2]`` source cells (row, col); non-navigable ones are dropped.
            offsets: ``[S]`` initial distances of the sources (m), default 0.

        Returns:
            ``[H, W]`` float64 field, ``inf`` on cells that cannot reach a source.
        """
        if key in self._fields:
            return self._fields[key]
        dist = np.full(self.free.shape, np.inf)
        sources = np.asarray(sources, dtype=np.int64).reshape(-1, 2)
        init = np.zeros(len(sources)) if offsets is None else np.asarray(offsets, dtype=np.float64)
        ok = self.free[sources[:, 0], sources[:, 1]]
        np.minimum.at(dist, (sources[ok, 0], sources[ok, 1]), init[ok])
        steps = [(dy, dx, self.res * np.hypot(dy, dx)) for dy, dx in _NEIGHBOURS]
        blocked = ~self.free
        while True:
            new = dist
            for dy, dx, cost in steps:
                new = np.minimum(new, _shift(dist, dy, dx, np.inf) + cost)
            new[blocked] = np.inf
            if np.array_equal(new, dist):
                break
            dist = new
        self._fields[key] = dist
        return dist

    def distance_at(self, field: np.ndarray, xy: np.ndarray) -> float:
        """Field value at a world point (nearest navigable cell's value plus the offset to it)."""
        cell = self.to_cell(xy)
        value = field[cell[0], cell[1]]
        if np.isfinite(value):
            return float(value)
        # off the navigable set (touching an obstacle): nearest finite cell within 0.5 m
        r = int(0.5 / self.res)
        r0, c0 = cell
        win = field[max(r0 - r, 0) : r0 + r + 1, max(c0 - r, 0) : c0 + r + 1]
        if not np.isfinite(win).any():
            return float("inf")
        rr, cc = np.nonzero(np.isfinite(win))
        cells = np.stack([rr + max(r0 - r, 0), cc + max(c0 - r, 0)], -1)
        d = np.linalg.norm(self.to_world(cells) - np.asarray(xy)[None], axis=-1)
        vals = field[cells[:, 0], cells[:, 1]] + d
        return float(vals.min())

    def shortest_path(
        self, field: np.ndarray, start: np.ndarray, smooth: bool = True
    ) -> np.ndarray:
        """World polyline ``[P, 2]`` from ``start`` down the field to a source.

        Steepest descent over the 8 neighbours, then (``smooth``) greedy line-of-sight
        shortcuts. The first point is ``start`` itself. Empty if the start cannot reach a source.
        """
        start = np.asarray(start, dtype=np.float64)
        cell = tuple(self.to_cell(start))
        if not np.isfinite(field[cell]):
            best = None
            for dy in range(-5, 6):
                for dx in range(-5, 6):
                    c = (cell[0] + dy, cell[1] + dx)
                    if (
                        0 <= c[0] < field.shape[0]
                        and 0 <= c[1] < field.shape[1]
                        and np.isfinite(field[c])
                    ):
                        if best is None or field[c] < field[best]:
                            best = c
            if best is None:
                return np.zeros((0, 2))
            cell = best
        cells = [cell]
        h, w = field.shape
        while field[cell] > 0:
            nxt = min(
                (
                    (cell[0] + dy, cell[1] + dx)
                    for dy, dx in _NEIGHBOURS
                    if 0 <= cell[0] + dy < h and 0 <= cell[1] + dx < w
                ),
                key=lambda c: field[c],
            )
            if field[nxt] >= field[cell]:
                break
            cell = nxt
            cells.append(cell)
        pts = np.concatenate([start[None], self.to_world(np.asarray(cells))[1:]], axis=0)
        if not smooth or len(pts) <= 2:
            return pts
        out, i = [pts[0]], 0
        while i < len(pts) - 1:
            j = len(pts) - 1
            while j > i + 1 and not self.line_of_sight(pts[i], pts[j]):
                j = max(i + 1, i + (j - i) // 2) if j - i > 8 else j - 1
            out.append(pts[j])
            i = j
        return np.asarray(out)

    @staticmethod
    def _largest_component(open_: np.ndarray) -> np.ndarray:
        """The largest 8-connected component of ``open_`` (flood fill by dilation)."""
        remaining = open_.copy()
        best = np.zeros_like(open_)
        while remaining.sum() > best.sum():
            seed = tuple(np.argwhere(remaining)[0])
            comp = np.zeros_like(open_)
            comp[seed] = True
            while True:
                grown = comp.copy()
                for dy, dx in _NEIGHBOURS:
                    grown |= _shift(comp, dy, dx, False)
                grown &= open_
                if np.array_equal(grown, comp):
                    break
                comp = grown
            remaining &= ~comp
            if comp.sum() > best.sum():
                best = comp
        return best
