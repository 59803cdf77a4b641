"""``navrl trial``'s analysis: paired differences and their standard errors, by hand."""

from __future__ import annotations

import math

import pytest

from rl_service.app.trial import analyse, markdown, paired


def _rec(seed: int, success: float, reward: float) -> dict:
    return {"seed": seed, "success": success, "reward": reward}


def test_paired_difference_by_hand():
    a = {("vln", 0): 1.0, ("vln", 1): 0.0, ("vln", 2): 1.0, ("vln", 3): 1.0, ("vln", 9): 1.0}
    b = {("vln", 0): 0.0, ("vln", 1): 0.0, ("vln", 2): 1.0, ("vln", 3): 0.0}
    got = paired(a, b)  # episode 9 has no partner and is left out
    # d = [1, 0, 0, 1]: mean 0.5, sample sd sqrt(1/3), se sqrt(1/3) / 2
    assert got["n"] == 4 and got["mean"] == pytest.approx(0.5)
    assert got["se"] == pytest.approx(math.sqrt(1 / 3) / 2)
    assert got["z"] == pytest.approx(0.5 / (math.sqrt(1 / 3) / 2))
    same = paired(b, b)
    assert same["mean"] == 0 and same["z"] == 0.0
    assert math.isnan(paired({("vln", 0): 1.0}, {("vln", 0): 0.0})["se"])


def test_analyse_pairs_by_episode_and_averages_samples():
    # two families, 3 episodes each; sampled values are per-episode means over 2 samples
    def arm(greedy, s0, s1):
        return {
            "greedy": {
                "vln": [_rec(i, *greedy[i]) for i in range(3)],
                "tracking": [_rec(0, 0, 0.5)],
            },
            "sample0": {"vln": [_rec(i, *s0[i]) for i in range(3)], "tracking": [_rec(0, 1, 1.0)]},
            "sample1": {"vln": [_rec(i, *s1[i]) for i in range(3)], "tracking": [_rec(0, 0, 0.0)]},
        }

    evals = {
        "sft": arm([(0, 0.1), (1, 0.9), (0, 0.2)], [(0, 0.0)] * 3, [(1, 1.0)] * 3),
        "grpo": arm([(1, 0.8), (1, 0.9), (0, 0.2)], [(1, 1.0)] * 3, [(1, 1.0)] * 3),
        "placebo": arm([(0, 0.1), (1, 0.9), (0, 0.2)], [(0, 0.0)] * 3, [(1, 1.0)] * 3),
    }
    rep = analyse(evals)
    vln = rep["arms"]["grpo"]["greedy"]["vln"]
    assert vln["success"]["mean"] == pytest.approx(2 / 3) and vln["success"]["n"] == 3
    # sampled SR of sft on vln: each episode (0 + 1) / 2 = 0.5
    assert rep["arms"]["sft"]["sampled"]["vln"]["success"]["mean"] == pytest.approx(0.5)
    c = rep["contrasts"]["grpo-sft"]
    # greedy reward d = [0.7, 0, 0] on vln: mean 0.7/3, sd of [0.7, 0, 0] = 0.7/sqrt(3)
    g = c["greedy"]["vln"]["reward"]
    assert g["mean"] == pytest.approx(0.7 / 3) and g["se"] == pytest.approx(
        0.7 / math.sqrt(3) / math.sqrt(3)
    )
    # sampled SR d = 0.5 on every vln episode: no spread; z infinite
    s = c["sampled"]["vln"]["success"]
    assert s["mean"] == pytest.approx(0.5) and s["se"] == 0 and s["z"] == math.inf
    # "all" pools the families' episodes: vln 3 + tracking 1 (d = 0 there)
    assert c["sampled"]["all"]["success"]["n"] == 4
    assert c["sampled"]["all"]["success"]["mean"] == pytest.approx(0.5 * 3 / 4)
    assert rep["target"]["met"] and "vln" in rep["target"]["families"]
    assert "grpo-placebo" in rep["contrasts"] and "placebo-sft" in rep["contrasts"]
    text = markdown(rep)
    assert "| grpo-placebo | SR |" in text and "**met**" in text


def test_target_not_met_when_grpo_equals_placebo():
    rows = {"greedy": {"vln": [_rec(i, i % 2, 0.5) for i in range(6)]}}
    rows |= {"sample0": rows["greedy"]}
    rep = analyse({"sft": rows, "grpo": rows, "placebo": rows})
    assert not rep["target"]["met"] and rep["target"]["families"] == []
    assert "**not met**" in markdown(rep)


def test_a_trial_with_greedy_evaluation_only_still_tabulates():
    rows = {"greedy": {"vln": [_rec(i, i % 2, 0.5) for i in range(4)]}}
    rep = analyse({"sft": rows, "grpo": rows, "placebo": rows})
    assert set(rep["arms"]["grpo"]) == {"greedy"} and "sampled" not in rep["contrasts"]["grpo-sft"]
    assert "| grpo | SR |" in markdown(rep) and not rep["target"]["met"]
