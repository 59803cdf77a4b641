"""Navigation and tracking metrics against hand-computed values."""

import math

import numpy as np
import pytest

from sim_worker.metrics import (
    aggregate,
    collision_rate,
    dtw,
    navigation_error,
    ndtw,
    oracle_success,
    path_efficiency,
    path_length,
    spl,
    tracking_rate,
)

SQRT2, SQRT5 = math.sqrt(2.0), math.sqrt(5.0)


# --------------------------------------------------------------------------- SPL, lengths


def test_spl_cases():
    # Shortest l = 4: a 5 m path gives 4 / max(5, 4) = 0.8; a 3 m path (stopped inside the
    # success radius) gives 4 / max(3, 4) = 1; a 16 m path 0.25.
    assert spl(True, 4.0, 5.0) == pytest.approx(0.8)
    assert spl(True, 4.0, 3.0) == 1.0
    assert spl(True, 4.0, 16.0) == pytest.approx(0.25)
    assert spl(False, 4.0, 4.0) == 0.0  # no success, no credit
    # Start at the goal: 1 on success (0 / 0 included), 0 on failure.
    assert spl(True, 0.0, 0.0) == 1.0
    assert spl(True, 0.0, 2.0) == 1.0
    assert spl(False, 0.0, 0.0) == 0.0
    assert path_efficiency(2.0, 8.0) == pytest.approx(0.25)


def test_path_length_hand_computed():
    # (0,0) -> (3,4): 5; (3,4) -> (3,10): 6; total 11. In 3D (1,2,2) from the origin is 3.
    assert path_length([[0, 0], [3, 4], [3, 10]]) == pytest.approx(11.0)
    assert path_length(np.array([[0, 0, 0], [1, 2, 2]])) == pytest.approx(3.0)
    assert path_length([[1.0, 1.0]]) == 0.0
    assert path_length(np.zeros((0, 2))) == 0.0


def test_navigation_error_and_oracle_success():
    assert navigation_error(3.5) == 3.5
    # OS: the minimum distance along the path against the radius, boundary included.
    assert oracle_success([5.0, 2.9, 4.0], 3.0) is True  # 2.9 <= 3 mid-path, even if it left
    assert oracle_success([5.0, 3.0], 3.0) is True
    assert oracle_success([5.0, 3.1, 3.01], 3.0) is False


# --------------------------------------------------------------------------- DTW, nDTW


def test_ndtw_identical_paths_is_one():
    path = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 2.0], [4.0, 2.5]])  # [4, 2]
    assert dtw(path, path) == 0.0
    assert ndtw(path, path) == 1.0


def test_dtw_hand_computed():
    # Q = (0,0), (1,0), (2,0); R = (0,1), (2,1). Point costs c(q_i, r_j):
    #   q1: 1, sqrt5      q2: sqrt2, sqrt2      q3: sqrt5, 1
    # D11 = 1;            D12 = sqrt5 + 1 = 3.236
    # D21 = sqrt2 + 1 = 2.414;  D22 = sqrt2 + min(D12, D21, D11) = sqrt2 + 1 = 2.414
    # D31 = sqrt5 + D21 = 4.650;  D32 = 1 + min(D22, D31, D21) = 1 + 2.414 = 3.414 = 2 + sqrt2
    q = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    r = [[0.0, 1.0], [2.0, 1.0]]
    assert dtw(q, r) == pytest.approx(2.0 + SQRT2)
    assert dtw(r, q) == pytest.approx(2.0 + SQRT2)  # DTW is symmetric
    # nDTW normalises by |R| d_th: |R| = 2, d_th = 3 -> exp(-3.414214 / 6) = 0.566071.
    assert ndtw(q, r) == pytest.approx(0.5660710980554744)
    # With the roles swapped |R| = 3: exp(-3.414214 / 9) = 0.684301.
    assert ndtw(r, q) == pytest.approx(0.6843012307405134)
    # d_th = 1: exp(-3.414214 / 2) = 0.181410.
    assert ndtw(q, r, threshold=1.0) == pytest.approx(math.exp(-(2.0 + SQRT2) / 2.0))


def test_ndtw_shifted_path():
    # R = (0,0)..(3,0); Q = R shifted 0.5 m sideways. Each diagonal match costs 0.5 and any
    # other warping adds a cell of cost >= 0.5, so DTW = 4 * 0.5 = 2;
    # nDTW = exp(-2 / (4 * 3)) = exp(-1/6) = 0.846482.
    r = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])  # [4, 2]
    assert dtw(r + [0.0, 0.5], r) == pytest.approx(2.0)
    assert ndtw(r + [0.0, 0.5], r) == pytest.approx(0.8464817248906141)


def test_dtw_single_points_and_3d():
    # One point each: DTW = their distance, |(1,2,2)| = 3. One vs two: 3 + |(1,2,2)-(0,0,1)|
    # = 3 + sqrt(1 + 4 + 1) = 3 + sqrt6.
    assert dtw([[0, 0, 0]], [[1, 2, 2]]) == pytest.approx(3.0)
    assert dtw([[1, 2, 2]], [[0, 0, 0], [0, 0, 1]]) == pytest.approx(3.0 + math.sqrt(6.0))


def _dtw_loops(q: np.ndarray, r: np.ndarray) -> float:
    """The textbook double loop, to check the anti-diagonal sweep."""
    acc = np.full((len(q) + 1, len(r) + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, len(q) + 1):
        for j in range(1, len(r) + 1):
            c = float(np.linalg.norm(q[i - 1] - r[j - 1]))
            acc[i, j] = c + min(acc[i - 1, j], acc[i, j - 1], acc[i - 1, j - 1])
    return float(acc[-1, -1])


def test_dtw_matches_the_double_loop():
    """The sweep adds the same costs in the same order as the double loop, but its point
    costs come from a vectorised norm and the loop's from a scalar one, which may differ in
    the last bit (another summation or FMA path). The bound, float64 unit roundoff
    u = eps / 2: a 2-D point cost sqrt(x^2 + y^2) is within 2u (relative) of the exact one
    in either way; a DP value is the float sum, in path order, of the costs along its
    best path (fl(a + c) is monotone in a, so the computed minimum is the minimum over
    paths of the computed path sums), L <= n + m - 1 non-negative terms, within
    (L - 1) u + 2u <= (n + m) u of the exact path sum. Both results are so within
    (n + m) u of the exact DTW, and of each other within (n + m) eps, to first order (the
    second-order terms, ~((n + m) u)^2, are covered by one more eps)."""
    eps = np.finfo(np.float64).eps
    rng = np.random.default_rng(0)
    for n, m in [(1, 5), (5, 1), (7, 7), (13, 4), (30, 45)]:
        q, r = rng.normal(size=(n, 2)), rng.normal(size=(m, 2))
        assert dtw(q, r) == pytest.approx(_dtw_loops(q, r), rel=(n + m + 1) * eps, abs=0)


def test_dtw_few_hundred_points_is_fast():
    t = np.linspace(0, 10, 400)
    q = np.stack([t, np.sin(t)], axis=1)  # [400, 2]
    assert 0.0 < ndtw(q, q[::2] + 0.1) < 1.0


# --------------------------------------------------------------------------- tracking, aggregate


def test_tracking_and_collision_rate():
    assert tracking_rate([True, True, False, True]) == pytest.approx(0.75)  # 3 of 4 steps
    assert tracking_rate(np.array([1, 0])) == pytest.approx(0.5)
    assert collision_rate([False, True, False, False]) == pytest.approx(0.25)  # 1 of 4


def test_aggregate_averages_each_key_over_the_episodes_having_it():
    # sr: (1 + 0) / 2 = 0.5; spl: (0.8 + 0) / 2 = 0.4; ndtw only in the second: 0.5.
    records = [{"sr": 1.0, "spl": 0.8}, {"sr": 0.0, "spl": 0.0, "ndtw": 0.5}, {"tr": 0.25}]
    out = aggregate(records)
    assert out == pytest.approx({"sr": 0.5, "spl": 0.4, "ndtw": 0.5, "tr": 0.25})
    assert list(out) == ["sr", "spl", "ndtw", "tr"]
    assert aggregate([{"success": True}, {"success": False}]) == {"success": 0.5}
    assert aggregate([]) == {}


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda: spl(True, -1.0, 2.0), "shortest: .* got -1.0"),
        (lambda: spl(True, 1.0, float("nan")), "path_length: .* got nan"),
        (lambda: spl(False, -1.0, 2.0), "shortest"),  # checked on failure too
        (lambda: spl("yes", 1.0, 2.0), "success: expected a bool"),
        (lambda: ndtw([], [[0, 0]]), "path: expected at least 1"),
        (lambda: ndtw([[0, 0]], [[0, 0, 0]]), "one dimension"),
        (lambda: ndtw([[0, np.nan]], [[0, 0]]), "path: expected finite"),
        (lambda: ndtw([[0, 0]], [[0, 0]], threshold=0.0), "threshold: .* got 0.0"),
        (lambda: path_length([1.0, 2.0]), r"points: expected points of shape"),
        (lambda: oracle_success([], 3.0), "goal_distances: expected a non-empty"),
        (lambda: oracle_success([2.0, -1.0], 3.0), r"goal_distances\[1\]: .* got -1.0"),
        (lambda: oracle_success([2.0], -3.0), "radius"),
        (lambda: navigation_error(float("nan")), "d_final: .* got nan"),
        (lambda: tracking_rate([]), "tracked: expected a non-empty"),
        (lambda: tracking_rate([1, 2]), "tracked: expected bools"),
        (lambda: collision_rate([]), "collided_episodes"),
        (lambda: aggregate([{"sr": 1.0}, {"sr": float("nan")}]), r"records\[1\]\['sr'\]"),
    ],
)
def test_bad_input_names_the_argument_and_value(call, match):
    with pytest.raises(ValueError, match=match):
        call()
