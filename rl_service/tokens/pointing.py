"""Dual-channel pointing geometry: image-grid indices and camera projection.

The paper's "Dual-Channel Pointing": the current view is split into ``H_g x W_g`` cells and a
projected point ``p = (u, v)`` in ``[0, 1]^2`` (u to the right, v downwards) gets the index

    r = min(H_g - 1, floor(H_g v)),  c = min(W_g - 1, floor(W_g u)),  i = r W_g + c.

Offers:
    grid_index: that equation, for scalars or arrays.
    cell_center: the ``(u, v)`` centre of a cell (for drawing and for decoding a token).
    project_points: world points -> ``(uv, visible)`` for a MuJoCo camera.
"""

from __future__ import annotations

import numpy as np

__all__ = ["cell_center", "grid_index", "project_points"]


def grid_index(
    u: float | np.ndarray, v: float | np.ndarray, h_g: int, w_g: int
) -> int | np.ndarray:
    """Flattened grid index of image points (paper eq. grid-pointing).

    Args:
        u: Horizontal image coordinate(s) in ``[0, 1]``, 0 at the left border.
        v: Vertical image coordinate(s) in ``[0, 1]``, 0 at the top border.
        h_g: Grid rows ``H_g``.
        w_g: Grid columns ``W_g``.

    Returns:
        An int for scalar input, else an int64 array of the broadcast shape. The borders
        ``u = 1`` and ``v = 1`` fall in the last column and row.

    Raises:
        ValueError: For a grid size below 1, or a coordinate outside ``[0, 1]`` or not finite
            (a point without a valid cell takes a reserved index instead, see
            :mod:`rl_service.tokens.vocab`).
    """
    if h_g < 1 or w_g < 1:
        raise ValueError(f"grid: expected h_g, w_g >= 1, got {h_g} x {w_g}")
    scalar = np.isscalar(u) and np.isscalar(v)
    u_arr, v_arr = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
    for name, arr in (("u", u_arr), ("v", v_arr)):
        bad = ~(np.isfinite(arr) & (arr >= 0.0) & (arr <= 1.0))
        if bad.any():
            raise ValueError(f"{name}: expected values in [0, 1], got {arr[bad].ravel()[0]!r}")
    r = np.minimum(h_g - 1, np.floor(h_g * v_arr)).astype(np.int64)
    c = np.minimum(w_g - 1, np.floor(w_g * u_arr)).astype(np.int64)
    index = r * w_g + c
    return int(index) if scalar else index


def cell_center(index: int | np.ndarray, h_g: int, w_g: int) -> np.ndarray:
    """Centre ``(u, v)`` of grid cell(s): ``[..., 2]`` in ``[0, 1]``.

    Raises:
        ValueError: For an index outside ``[0, h_g * w_g)``.
    """
    idx = np.asarray(index, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= h_g * w_g):
        raise ValueError(
            f"index: expected values in [0, {h_g * w_g}), got {idx.min()}..{idx.max()}"
        )
    r, c = np.divmod(idx, w_g)
    return np.stack([(c + 0.5) / w_g, (r + 0.5) / h_g], axis=-1)


def project_points(
    points_world: np.ndarray,
    cam_pos: np.ndarray,
    cam_xmat: np.ndarray,
    fovy_deg: float,
    width: int,
    height: int,
    near: float = 1e-3,  # m
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into a MuJoCo camera's image.

    A MuJoCo camera frame (``data.cam_xmat``, columns are the camera axes in world
    coordinates) looks along its -z axis with +x to the right and +y up in the image;
    ``fovy`` is the vertical field of view. With ``p_c = R^T (p - cam_pos)`` and
    ``f = (height / 2) / tan(fovy / 2)`` pixels, the pixel is
    ``(width / 2 + f x_c / -z_c, height / 2 - f y_c / -z_c)`` and ``(u, v)`` is that divided by
    ``(width, height)``.

    Args:
        points_world: ``[N, 3]`` (or ``[3]``) points in world coordinates (m).
        cam_pos: ``[3]`` camera position (m).
        cam_xmat: ``[9]`` or ``[3, 3]`` camera orientation (MuJoCo row-major ``xmat``).
        fovy_deg: Vertical field of view (deg).
        width: Image width (px).
        height: Image height (px).
        near: Points closer than this along the view axis count as not visible (m).

    Returns:
        ``(uv [N, 2], visible [N])``: image coordinates (NaN for points at or behind the near
        plane) and whether each point lies in front of the camera and inside the image
        (borders included).
    """
    pts = np.atleast_2d(np.asarray(points_world, dtype=np.float64))
    if pts.shape[-1] != 3:
        raise ValueError(f"points_world: expected shape [N, 3], got {pts.shape}")
    rot = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3)
    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"fovy_deg: expected a value in (0, 180), got {fovy_deg!r}")
    local = (pts - np.asarray(cam_pos, dtype=np.float64)) @ rot  # [N, 3] = R^T (p - c)
    depth = -local[:, 2]  # [N] distance along the view axis
    focal = 0.5 * height / np.tan(np.radians(fovy_deg) / 2.0)  # px
    in_front = depth > near
    safe = np.where(in_front, depth, 1.0)
    px = 0.5 * width + focal * local[:, 0] / safe
    py = 0.5 * height - focal * local[:, 1] / safe
    uv = np.stack([px / width, py / height], axis=-1)  # [N, 2]
    # Snap float noise at the borders (tan(45 deg) is not exactly 1) onto the border itself.
    for edge in (0.0, 1.0):
        uv = np.where(np.abs(uv - edge) < 1e-9, edge, uv)
    uv[~in_front] = np.nan
    with np.errstate(invalid="ignore"):
        inside = (uv >= 0.0).all(axis=-1) & (uv <= 1.0).all(axis=-1)
    return uv, in_front & inside
