"""Terminal rewards against hand-computed values, with the arithmetic in the comments.

Paper constants (the config defaults) used below:
    VLN: sigma_d = 3.0, d_clip = 2.0, timeout penalty 0.25.
    OBJ: sigma_d = 3.0, d_clip = 1.0, PL weight 0.25, proximity weight 0.25.
    EVT: alpha_0 = 0.14, sigma_alpha = 0.35, band [1.5, 3.0], sigma_near = 0.35,
         sigma_far = 1.0, weights 0.7 / 0.3, collision 0.5, T_0 = 300.
"""

import math

import numpy as np
import pytest

from rl_service.config import EVTRewardConfig, OBJRewardConfig, VLNRewardConfig
from sim_worker.rewards import (
    RewardTerms,
    evt_bearing_factor,
    evt_quality,
    evt_range_factor,
    motion_match,
    reward_evt,
    reward_obj,
    reward_vln,
)

# exp(-4/9): the VLN kernel at the clip, max(d, 2)^2 / 3^2 = 4 / 9.
EXP_4_9 = 0.6411803884299546


def assert_additive(r: RewardTerms) -> None:
    """The total is exactly the left-to-right sum of the additive terms."""
    assert r.total == sum(r.terms[k] for k in r.additive)


# --------------------------------------------------------------------------- VLN


def test_vln_success_with_ndtw_bonus_inside_the_clip():
    # success_term = 1 + nDTW = 1 + 0.8 = 1.8.
    # d_T = 1.0 < d_clip = 2.0, so the kernel reads exp(-2^2 / 3^2) = exp(-4/9) = 0.641180.
    # No timeout. R = 1.8 + 0.641180 = 2.441180.
    r = reward_vln(True, 0.8, 1.0, False)
    assert r.terms["success_term"] == pytest.approx(1.8)
    assert r.terms["proximity"] == pytest.approx(EXP_4_9)
    assert r.terms["timeout_penalty"] == 0.0
    assert r.total == pytest.approx(2.4411803884299546)
    assert r.additive == ("success_term", "proximity", "timeout_penalty")
    assert_additive(r)


@pytest.mark.parametrize("d_final", [0.0, 0.5, 1.99, 2.0])
def test_vln_kernel_is_flat_up_to_and_at_the_clip(d_final):
    # max(d_T, 2.0) = 2.0 for every d_T <= 2.0: exp(-4/9) = 0.641180. Were the kernel
    # exp(-d^2 / (2 sigma^2)) it would read exp(-4/18) = 0.800737 instead.
    assert reward_vln(False, 0.0, d_final, False).terms["proximity"] == pytest.approx(EXP_4_9)


def test_vln_kernel_outside_the_clip():
    # d_T = 2.5: exp(-6.25/9) = 0.499352.  d_T = 3.0 = sigma_d: exp(-9/9) = exp(-1) = 0.367879.
    assert reward_vln(False, 0.0, 2.5, False).total == pytest.approx(0.4993517885992762)
    assert reward_vln(False, 0.0, 3.0, False).total == pytest.approx(0.36787944117144233)


def test_vln_timeout_penalty():
    # Failure (no success term), d_T = 6: exp(-36/9) = exp(-4) = 0.018316; timeout -0.25.
    # R = 0.018316 - 0.25 = -0.231684.
    r = reward_vln(False, 0.3, 6.0, True)
    assert r.terms["success_term"] == 0.0  # nDTW pays only on success
    assert r.terms["timeout_penalty"] == -0.25
    assert r.total == pytest.approx(0.01831563888873418 - 0.25)
    assert_additive(r)


def test_vln_success_without_path_fidelity_pays_once():
    # nDTW = 0: success_term = 1; d_T = 2.9 > 2: exp(-8.41/9) = exp(-0.934444) = 0.392804.
    r = reward_vln(True, 0.0, 2.9, False)
    assert r.total == pytest.approx(1.0 + math.exp(-8.41 / 9))
    assert r.total == pytest.approx(1.392804, abs=1e-6)


def test_vln_constants_come_from_config():
    # sigma_d = 1, d_clip = 0.5, penalty 1: d_T = 1 -> exp(-1) = 0.367879; R = 0.367879 - 1.
    cfg = VLNRewardConfig(sigma_d=1.0, d_clip=0.5, timeout_penalty=1.0)
    assert reward_vln(False, 0.0, 1.0, True, cfg).total == pytest.approx(0.36787944117 - 1.0)


# --------------------------------------------------------------------------- OBJ


def test_obj_success_long_path():
    # d0 = 4, l = 10: PL = 4 / max(4, 10) = 0.4; success_term = 1 + 0.25 * 0.4 = 1.1.
    # d_T = 0.5 < d_clip = 1.0: 0.25 exp(-1/9) = 0.25 * 0.894839 = 0.223710.
    # R = 1.1 + 0.223710 = 1.323710.
    r = reward_obj(True, 4.0, 10.0, 0.5)
    assert r.terms["path_efficiency"] == pytest.approx(0.4)
    assert r.terms["success_term"] == pytest.approx(1.1)
    assert r.terms["proximity"] == pytest.approx(0.22370982920359245)
    assert r.total == pytest.approx(1.3237098292035925)
    assert r.additive == ("success_term", "proximity")
    assert_additive(r)


def test_obj_success_short_path():
    # l = 3 < d0 = 4 (stopped inside the 1 m radius): PL = 4 / max(4, 3) = 1;
    # success_term = 1 + 0.25 = 1.25. d_T = 1.0 is at the clip: 0.25 exp(-1/9) = 0.223710.
    r = reward_obj(True, 4.0, 3.0, 1.0)
    assert r.terms["path_efficiency"] == 1.0
    assert r.total == pytest.approx(1.25 + 0.22370982920359245)


def test_obj_clip_both_sides():
    # d_T <= 1: 0.25 exp(-1/9) = 0.223710.  d_T = 2 > 1: 0.25 exp(-4/9) = 0.25 * 0.641180
    # = 0.160295. Were d_clip the VLN value 2.0, d_T = 0.5 would give 0.160295 too.
    for d in (0.0, 0.5, 1.0):
        assert reward_obj(False, 4.0, 3.0, d).total == pytest.approx(0.22370982920359245)
    assert reward_obj(False, 4.0, 3.0, 2.0).total == pytest.approx(0.25 * EXP_4_9)


def test_obj_failure_reports_pl_without_paying_it():
    # d0 = 5, l = 20: PL = 0.25, reported but not paid; d_T = 3: 0.25 exp(-1) = 0.091970.
    r = reward_obj(False, 5.0, 20.0, 3.0)
    assert r.terms["path_efficiency"] == pytest.approx(0.25)
    assert r.terms["success_term"] == 0.0
    assert r.total == pytest.approx(0.25 * 0.36787944117144233)


@pytest.mark.parametrize("length", [0.0, 2.0])
def test_obj_start_at_goal_counts_as_efficient(length):
    # d0 = 0: PL = 1 by convention (0 / 0 included); success_term = 1.25, d_T = 0 -> 0.223710.
    r = reward_obj(True, 0.0, length, 0.0)
    assert r.terms["path_efficiency"] == 1.0
    assert r.total == pytest.approx(1.25 + 0.22370982920359245)


def test_obj_constants_come_from_config():
    # Bonus 1, weight 1, clip 0: d0 = 2, l = 4 -> PL = 0.5, success 1.5; d_T = 3 -> exp(-1).
    cfg = OBJRewardConfig(efficiency_bonus=1.0, proximity_weight=1.0, d_clip=0.0)
    assert reward_obj(True, 2.0, 4.0, 3.0, cfg).total == pytest.approx(1.5 + 0.36787944117)


# --------------------------------------------------------------------------- EVT factors


@pytest.mark.parametrize("alpha", [0.0, 0.1, -0.1, 0.14, -0.14])
def test_bearing_factor_is_exactly_one_in_the_dead_zone(alpha):
    # |alpha| <= alpha_0 = 0.14 (boundary included): c = 1 exactly, no jitter variance.
    assert evt_bearing_factor(alpha) == 1.0


def test_bearing_factor_outside_the_dead_zone():
    # |alpha| = 0.49: excess 0.35 = sigma_alpha -> exp(-0.35^2 / (2 * 0.35^2)) = exp(-0.5)
    # = 0.606531. |alpha| = 0.84: excess 0.7 = 2 sigma -> exp(-4/2) = exp(-2) = 0.135335.
    assert evt_bearing_factor(0.49) == pytest.approx(0.6065306597126334)
    assert evt_bearing_factor(-0.49) == pytest.approx(0.6065306597126334)
    assert evt_bearing_factor(0.84) == pytest.approx(0.1353352832366127)
    # Just past the boundary the factor is continuous: excess 1e-6 -> 1 - ~4e-12.
    assert evt_bearing_factor(0.140001) == pytest.approx(1.0, abs=1e-9)
    assert evt_bearing_factor(0.140001) < 1.0


@pytest.mark.parametrize("delta", [1.5, 2.2, 3.0])
def test_range_factor_is_exactly_one_in_the_band(delta):
    # 1.5 <= delta <= 3.0 (both edges included): b = 1.
    assert evt_range_factor(delta) == 1.0


def test_range_factor_below_and_above_the_band():
    # Below: 1.15 is 0.35 = sigma_near short -> exp(-0.5) = 0.606531; 0.8 is 0.7 short ->
    # exp(-2) = 0.135335. Were sigma_far (1.0) used here, 1.15 would give exp(-0.06125).
    assert evt_range_factor(1.15) == pytest.approx(0.6065306597126334)
    assert evt_range_factor(0.8) == pytest.approx(0.1353352832366127)
    # Above: 4.0 is 1.0 = sigma_far over -> exp(-0.5); 5.0 is 2.0 over -> exp(-2).
    assert evt_range_factor(4.0) == pytest.approx(0.6065306597126334)
    assert evt_range_factor(5.0) == pytest.approx(0.1353352832366127)
    # delta = 0 (touching): (1.5 / 0.35)^2 / 2 = 9.183673 -> exp(-9.183673) = 1.0260e-4.
    assert evt_range_factor(0.0) == pytest.approx(math.exp(-(1.5**2) / (2 * 0.35**2)))


def test_factors_vectorise():
    alpha = np.array([0.0, 0.49, -0.84])  # [3]
    delta = np.array([[2.0, 1.15], [4.0, 5.0]])  # [2, 2]
    c, b = evt_bearing_factor(alpha), evt_range_factor(delta)
    assert isinstance(c, np.ndarray) and c.shape == (3,)
    assert c == pytest.approx([1.0, 0.6065306597126334, 0.1353352832366127])
    assert b.shape == (2, 2)
    assert b.ravel() == pytest.approx([1.0, 0.60653066, 0.60653066, 0.13533528])
    assert isinstance(evt_bearing_factor(0.3), float)


def test_quality_is_the_product():
    # v = 1, alpha = 0.49 (c = exp(-0.5)), delta = 4.0 (b = exp(-0.5)): q = exp(-1) = 0.367879.
    assert evt_quality(True, 0.49, 4.0) == pytest.approx(0.36787944117144233)
    # In the dead zone and the band: q = 1. Invisible: q = 0 whatever the geometry.
    assert evt_quality(1, 0.0, 2.0) == 1.0
    assert evt_quality(False, 0.0, 2.0) == 0.0
    q = evt_quality(np.array([True, False, True]), np.array([0.0, 0.0, 0.49]), 2.0)  # [3]
    assert q == pytest.approx([1.0, 0.0, 0.6065306597126334])


def test_factor_constants_come_from_config():
    # alpha_0 = 0, sigma_alpha = 1: c(1) = exp(-1/2). band [2, 4], sigma_near 1: b(1) = exp(-1/2).
    cfg = EVTRewardConfig(alpha0=0.0, sigma_alpha=1.0, band_low=2.0, band_high=4.0, sigma_near=1.0)
    assert evt_bearing_factor(1.0, cfg) == pytest.approx(0.6065306597126334)
    assert evt_range_factor(1.0, cfg) == pytest.approx(0.6065306597126334)
    assert evt_range_factor(3.5, cfg) == 1.0  # inside [2, 4]; the default band ends at 3


# --------------------------------------------------------------------------- EVT reward

Q3 = [1.0, 1.0, 0.5]
M3 = [1.0, 0.0, 0.5]
# Per step 0.7 q + 0.3 m: 0.7 + 0.3 = 1.0, 0.7 + 0 = 0.7, 0.35 + 0.15 = 0.5; sum = 2.2.


def test_evt_early_end_below_t0_divides_by_t0():
    # T = 3 < T_0 = 300 on an early end: T_norm = 300, persistence = 2.2 / 300 = 0.007333.
    # Collision: -0.5, no success. R = -0.5 + 0.007333 = -0.492667.
    r = reward_evt(False, True, Q3, M3, natural_end=False)
    assert r.terms["t_norm"] == 300.0
    assert r.terms["persistence"] == pytest.approx(2.2 / 300)
    assert r.terms["collision_penalty"] == -0.5
    assert r.total == pytest.approx(-0.5 + 2.2 / 300)
    assert r.terms["mean_quality"] == pytest.approx(2.5 / 3)  # (1 + 1 + 0.5) / 3
    assert r.terms["mean_motion"] == pytest.approx(0.5)  # (1 + 0 + 0.5) / 3
    assert r.additive == ("success_term", "collision_penalty", "persistence")
    assert_additive(r)


def test_evt_natural_end_divides_by_t():
    # Natural end: T_norm = T = 3, persistence = 2.2 / 3 = 0.733333; success +1.
    # R = 1 + 0.733333 = 1.733333.
    r = reward_evt(True, False, Q3, M3, natural_end=True)
    assert r.terms["t_norm"] == 3.0
    assert r.total == pytest.approx(1.0 + 2.2 / 3)
    assert_additive(r)


def test_evt_early_end_beyond_t0_divides_by_t():
    # T = 400 > T_0: T_norm = max(400, 300) = 400. q = 0.5, m = 0 each step: 0.35 per step,
    # sum 140, persistence 140 / 400 = 0.35 (dividing by T_0 would give 0.466667).
    r = reward_evt(False, False, np.full(400, 0.5), np.zeros(400), natural_end=False)
    assert r.terms["t_norm"] == 400.0
    assert r.total == pytest.approx(0.35)


def test_evt_all_terms_together():
    # Success and collision with perfect steps on a natural end of T = 10:
    # 1 - 0.5 + (10 * (0.7 + 0.3)) / 10 = 1.5.
    assert reward_evt(True, True, [1.0] * 10, [1.0] * 10, True).total == pytest.approx(1.5)


def test_evt_zero_steps():
    # T = 0: the sum is 0, no division; early T_norm = 300, natural T_norm = 0.
    early = reward_evt(False, False, [], [], natural_end=False)
    natural = reward_evt(True, False, [], [], natural_end=True)
    assert (early.total, early.terms["t_norm"]) == (0.0, 300.0)
    assert (natural.total, natural.terms["t_norm"]) == (1.0, 0.0)
    assert natural.terms["mean_quality"] == 0.0


def test_evt_constants_come_from_config():
    # Weights 0.5 / 0.5, collision 1, T_0 = 6: early end of T = 3 -> T_norm 6;
    # per step 0.5 q + 0.5 m: 1.0, 0.5, 0.5 -> sum 2.0; R = -1 + 2 / 6 = -0.666667.
    cfg = EVTRewardConfig(w_quality=0.5, w_motion=0.5, collision_penalty=1.0, t0=6)
    assert reward_evt(False, True, Q3, M3, False, cfg).total == pytest.approx(-1 + 2 / 6)


def test_evt_length_mismatch_names_both_lengths():
    with pytest.raises(ValueError, match=r"len\(q\)=3 and len\(m\)=2"):
        reward_evt(False, False, Q3, [1.0, 1.0], True)


# --------------------------------------------------------------------------- terms and info


def test_as_info_is_flat_and_total_is_exact():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q, m = rng.random(7), rng.random(7)
        for r in (
            reward_vln(bool(rng.random() < 0.5), rng.random(), 5 * rng.random(), True),
            reward_obj(True, 5 * rng.random(), 9 * rng.random(), 3 * rng.random()),
            reward_evt(True, True, q, m, bool(rng.random() < 0.5)),
        ):
            assert_additive(r)
    info = reward_vln(True, 0.5, 1.0, False).as_info()
    assert set(info) == {
        "reward_total",
        "reward_success_term",
        "reward_proximity",
        "reward_timeout_penalty",
        "reward_ndtw",
    }
    assert all(isinstance(v, float) for v in info.values())
    assert info["reward_total"] == pytest.approx(1.5 + EXP_4_9)


def test_reward_terms_is_frozen():
    r = reward_vln(True, 0.5, 1.0, False)
    with pytest.raises(AttributeError):
        r.total = 0.0  # type: ignore[misc]


# --------------------------------------------------------------------------- motion match


def test_motion_match_hand_computed():
    # Waypoint errors 0.3 and 0.7 (x, y only; the heading column differs and is ignored):
    # ADE = 0.5 = scale -> m = exp(-1) = 0.367879. scale = 1 -> exp(-0.5) = 0.606531.
    plan = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])  # [K=2, 3]
    oracle = np.array([[0.0, 0.3, 1.0], [1.0, -0.7, 2.0]])  # [K=2, 3]
    assert motion_match(plan, oracle) == pytest.approx(0.36787944117144233)
    assert motion_match(plan, oracle, scale=1.0) == pytest.approx(0.6065306597126334)
    # A 3-4-5 offset of every waypoint: ADE = 5 -> exp(-5 / 0.5) = exp(-10) = 4.54e-5.
    assert motion_match(plan[:, :2], plan[:, :2] + [3.0, 4.0]) == pytest.approx(math.exp(-10))
    assert motion_match(plan, plan) == 1.0


def test_motion_match_rejects_bad_shapes():
    with pytest.raises(ValueError, match="got 2 and 3"):
        motion_match(np.zeros((2, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"plan_waypoints: expected shape \[K, 2\+\]"):
        motion_match(np.zeros(4), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="scale"):
        motion_match(np.zeros((2, 2)), np.zeros((2, 2)), scale=0.0)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda: reward_vln(True, float("nan"), 1.0, False), "ndtw: .* got nan"),
        (lambda: reward_vln(True, 1.2, 1.0, False), "ndtw: .* got 1.2"),
        (lambda: reward_vln(True, -0.1, 1.0, False), "ndtw: .* got -0.1"),
        (lambda: reward_vln(True, 0.5, -1.0, False), "d_final: .* got -1.0"),
        (lambda: reward_vln(True, 0.5, float("nan"), False), "d_final: .* got nan"),
        (lambda: reward_vln(2, 0.5, 1.0, False), "success: expected a bool, got 2"),
        (lambda: reward_obj(True, -4.0, 1.0, 1.0), "d_initial: .* got -4.0"),
        (lambda: reward_obj(True, 4.0, float("inf"), 1.0), "path_length: .* got inf"),
        (lambda: reward_obj(True, 4.0, 1.0, float("nan")), "d_final: .* got nan"),
        (lambda: reward_evt(True, False, [0.5, 1.5], [0, 0], True), r"q\[1\]: .* got 1.5"),
        (lambda: reward_evt(True, False, [0.5], [-0.1], True), r"m\[0\]: .* got -0.1"),
        (lambda: reward_evt(True, False, [np.nan], [0.0], True), r"q\[0\]: .* got nan"),
        (lambda: reward_evt(True, False, [[0.5]], [[0.5]], True), "q: expected a 1-D"),
        (lambda: evt_bearing_factor(float("nan")), "alpha: .* got nan"),
        (lambda: evt_bearing_factor(np.array([0.1, np.inf])), r"alpha\[1\]: .* got inf"),
        (lambda: evt_range_factor(-0.5), "delta: .* got -0.5"),
        (lambda: evt_quality(2, 0.0, 2.0), "visible: .* got 2"),
    ],
)
def test_bad_input_names_the_argument_and_value(call, match):
    with pytest.raises(ValueError, match=match):
        call()
