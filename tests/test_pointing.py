"""Grid indexing and camera projection against hand-computed points."""

import numpy as np
import pytest

from rl_service.tokens.pointing import cell_center, grid_index, project_points


def test_grid_index_hand_computed():
    # H_g = 4 rows, W_g = 6 columns: r = floor(4 v), c = floor(6 u), i = 6 r + c.
    assert grid_index(0.0, 0.0, 4, 6) == 0
    assert grid_index(0.5, 0.5, 4, 6) == 2 * 6 + 3  # r = 2, c = 3
    assert grid_index(0.99, 0.24, 4, 6) == 0 * 6 + 5  # r = floor(0.96) = 0, c = floor(5.94) = 5
    assert grid_index(1 / 6, 0.25, 4, 6) == 1 * 6 + 1  # exactly on the cell boundaries
    # The borders u = 1 and v = 1 fall into the last column / row (the min{} of the paper).
    assert grid_index(1.0, 0.0, 4, 6) == 5
    assert grid_index(0.0, 1.0, 4, 6) == 3 * 6
    assert grid_index(1.0, 1.0, 4, 6) == 4 * 6 - 1


def test_grid_index_vectorised_matches_scalar():
    rng = np.random.default_rng(0)
    u, v = rng.random(200), rng.random(200)
    u[:3], v[:3] = 1.0, (0.0, 1.0, 0.5)
    vec = grid_index(u, v, 5, 7)
    assert vec.dtype == np.int64 and vec.shape == (200,)
    assert [grid_index(float(a), float(b), 5, 7) for a, b in zip(u, v, strict=True)] == vec.tolist()
    assert vec.max() <= 34 and vec.min() >= 0


@pytest.mark.parametrize("u,v", [(-0.01, 0.5), (0.5, 1.01), (np.nan, 0.2), (0.2, np.inf)])
def test_grid_index_rejects_points_outside_the_image(u, v):
    with pytest.raises(ValueError, match="expected values in \\[0, 1\\]"):
        grid_index(u, v, 4, 4)


def test_cell_center_inverts_grid_index():
    centers = cell_center(np.arange(12), 3, 4)
    assert np.allclose(centers[0], (0.125, 1 / 6))
    assert np.allclose(centers[11], (0.875, 5 / 6))
    assert grid_index(centers[:, 0], centers[:, 1], 3, 4).tolist() == list(range(12))
    with pytest.raises(ValueError):
        cell_center(12, 3, 4)


def _camera_looking_along_world_x():
    # Camera at (0, 0, 1): camera -z (forward) = world +x, camera +x (right) = world -y,
    # camera +y (up) = world +z. Columns of xmat are the camera axes in world coordinates.
    right, up, back = np.array([0, -1, 0]), np.array([0, 0, 1]), np.array([-1, 0, 0])
    xmat = np.stack([right, up, back], axis=1).astype(float)
    return np.array([0.0, 0.0, 1.0]), xmat.reshape(-1)


def test_project_points_hand_computed():
    pos, xmat = _camera_looking_along_world_x()
    # fovy 90 deg, 100 x 80 px: f = 40 / tan(45 deg) = 40 px.
    pts = np.array(
        [
            [2.0, 0.0, 1.0],  # straight ahead: image centre
            [2.0, -1.0, 1.0],  # 1 m to the right at depth 2: px = 50 + 40 * 0.5 = 70
            [4.0, 0.0, 3.0],  # 2 m up at depth 4: py = 40 - 40 * 0.5 = 20
            [2.0, 0.0, 3.0],  # up 2 at depth 2: py = 40 - 40 = 0 -> top border, visible
            [1.0, 0.0, 0.0],  # down 1 at depth 1: py = 80 -> bottom border v = 1, visible
            [2.0, -3.0, 1.0],  # right 3 at depth 2: px = 50 + 60 = 110 -> outside
            [-2.0, 0.0, 1.0],  # behind the camera
        ]
    )
    uv, visible = project_points(pts, pos, xmat, 90.0, 100, 80)
    assert np.allclose(uv[0], (0.5, 0.5))
    assert np.allclose(uv[1], (0.7, 0.5))
    assert np.allclose(uv[2], (0.5, 0.25))
    assert np.allclose(uv[3], (0.5, 0.0)) and uv[3, 1] == 0.0
    assert np.allclose(uv[4], (0.5, 1.0)) and uv[4, 1] == 1.0
    assert np.allclose(uv[5], (1.1, 0.5))
    assert np.isnan(uv[6]).all()
    assert visible.tolist() == [True, True, True, True, True, False, False]
    # Border points map to the last row of the grid, as the paper's min{} requires.
    assert grid_index(uv[4, 0], uv[4, 1], 4, 4) == 3 * 4 + 2


def test_project_points_matches_mujoco_camera():
    mujoco = pytest.importorskip("mujoco")
    xml = """
    <mujoco><worldbody>
      <body pos="0 0 1" euler="0 -90 -90"><camera name="c" fovy="60"/></body>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    pos, xmat = data.cam_xpos[0], data.cam_xmat[0]
    forward = -xmat.reshape(3, 3)[:, 2]
    uv, visible = project_points(pos + 3.0 * forward, pos, xmat, 60.0, 64, 48)
    assert visible[0] and np.allclose(uv[0], (0.5, 0.5))
    # A point behind the MuJoCo camera is never visible.
    _, visible = project_points(pos - 3.0 * forward, pos, xmat, 60.0, 64, 48)
    assert not visible[0]
