"""The cross-iteration gradient signal: products of different iterations' gradients, by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from learner.grpo.noise import CrossIteration, GradientNoise, cross_noise_scale

# three iterations' update gradients m_1 = (1, 0), m_2 = (1, 1), m_3 = (2, 1)
M = [(1.0, 0.0), (1.0, 1.0), (2.0, 1.0)]


def _gram() -> np.ndarray:
    cross = CrossIteration()
    for m in M:
        cross.add(torch.tensor(m))
    return cross.gram()


def test_the_gram_matrix_is_every_pair_of_iterations_products():
    # m1.m2 = 1, m1.m3 = 2, m2.m3 = 3; |m1|^2 = 1, |m2|^2 = 2, |m3|^2 = 5
    assert _gram().tolist() == [[1, 1, 2], [1, 2, 3], [2, 3, 5]]
    cross = CrossIteration()
    cross.add(torch.ones(2))
    with pytest.raises(ValueError, match="expected 2 values, got 3"):
        cross.add(torch.ones(3))


def test_cross_iteration_signal_noise_scale_and_jackknife_by_hand():
    noise = np.array([4.0, 2.0, 6.0])
    in_signal = np.array([1.0, 2.0, 0.0])
    got = cross_noise_scale(_gram(), noise, in_signal)
    # signal: the mean of the off-diagonal products (1 + 2 + 3) / 3 = 2
    assert got["iterations"] == 3 and got["signal_mean"] == pytest.approx(2.0)
    # leave one out: without 1 -> m2.m3 = 3, without 2 -> m1.m3 = 2, without 3 -> m1.m2 = 1;
    # jackknife var = (n-1)/n * sum (loo - mean)^2 = 2/3 * (1 + 0 + 1) = 4/3
    assert got["signal_se"] == pytest.approx(math.sqrt(4 / 3))
    # noise: mean 4; its jackknife SE is sd / sqrt(n) = 2 / sqrt(3)
    assert got["noise_mean"] == pytest.approx(4.0)
    assert got["noise_se"] == pytest.approx(2 / math.sqrt(3))
    # groups = 4 / 2 = 2; leave one out: (2+6)/2 / 3, (4+6)/2 / 2, (4+2)/2 / 1 = 4/3, 5/2, 3
    assert got["groups"] == pytest.approx(2.0)
    loo = np.array([4 / 3, 5 / 2, 3.0])
    assert got["groups_se"] == pytest.approx(math.sqrt(2 / 3 * ((loo - loo.mean()) ** 2).sum()))
    # the 2-sigma lower bound: 4 / (2 + 2 sqrt(4/3))
    assert got["groups_low"] == pytest.approx(4 / (2 + 2 * math.sqrt(4 / 3)))
    # in - cross: 1 - 2 = -1; leave one out: 1 - 3, 0.5 - 2, 1.5 - 1 = -2, -1.5, 0.5
    assert got["in_minus_cross"] == pytest.approx(-1.0)
    d = np.array([-2.0, -1.5, 0.5])
    assert got["in_minus_cross_se"] == pytest.approx(math.sqrt(2 / 3 * ((d - d.mean()) ** 2).sum()))


def test_too_few_iterations_and_a_non_positive_signal_give_none():
    two = cross_noise_scale(_gram()[:2, :2], np.array([1.0, 1.0]))
    assert two["signal_mean"] == pytest.approx(1.0) and two["signal_se"] is None
    assert two["groups"] == pytest.approx(1.0) and two["groups_se"] is None
    opposed = np.array([[1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])
    neg = cross_noise_scale(opposed, np.ones(3))
    assert neg["signal_mean"] == pytest.approx(-1.0) and neg["groups"] is None
    with pytest.raises(ValueError, match="symmetric"):
        cross_noise_scale(np.array([[1.0, 2.0], [0.0, 1.0]]), np.ones(2))
    with pytest.raises(ValueError, match="3 per-iteration"):
        cross_noise_scale(_gram(), np.ones(2))


def test_a_shared_offset_within_iterations_biases_the_in_iteration_signal_only():
    """Groups of one update share a random offset c_t (a within-iteration dependence):
    g_ti = G + c_t + e_ti with |G|^2 = 1, Cov c = I (2-d), Cov e = 4 I. The in-iteration
    pairs estimate |G|^2 + tr Cov c = 3; the cross-iteration U-statistic estimates 1."""
    rng = np.random.default_rng(0)
    cross, in_signal, noise = CrossIteration(), [], []
    for _ in range(400):
        offset = rng.normal(size=2)
        groups = GradientNoise()
        for _ in range(8):
            groups.add(torch.tensor(np.array([1.0, 0.0]) + offset + 2 * rng.normal(size=2)))
        r = groups.result()
        in_signal.append(r["grad_signal"])
        noise.append(r["grad_noise"])
        cross.add(groups.mean())
    got = cross_noise_scale(cross.gram(), np.array(noise), np.array(in_signal))
    assert abs(got["signal_mean"] - 1.0) < 4 * got["signal_se"]
    assert got["signal_se"] < 0.3
    assert got["in_minus_cross"] > 4 * got["in_minus_cross_se"]  # the dependence shows
    assert abs(got["in_minus_cross"] - 2.0) < 4 * got["in_minus_cross_se"]
