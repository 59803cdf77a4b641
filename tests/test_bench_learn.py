"""``navrl bench learn``: GRPO beats its placebo on the probe task over the real fleet.

The small version: both arms side by side, 14 iterations each of 8 seeds x 8 rollouts at
lr 1e-2 (the bench runs 150 at 3e-3; 1e-2 starts learning sooner and is unstable later),
to the iteration count, not a time budget: over 30 repeats on this 2-core machine (AMD EPYC,
other jobs beside it) an arm's 14 iterations took 50-168 s, and in 5 of them an arm ran
past the 150 s budget this test had, whose SIGINT stops an arm in the iteration it is in
(short of 14, a failure). The budget here is a guard against a hang only.

The margin, from the measured effect and its spread: over those 30 repeats (and one
more), GRPO minus placebo (final success: the last 5 iterations' mean, 320 episodes per
arm) was 0.51-0.74, mean 0.62, sd 0.060; the placebo arm ended at 0.06-0.14, sd 0.018. A
loop that loses the sign of the advantage, its pairing with the tokens, or the weights on
their way to the inference server leaves the GRPO arm a placebo (or worse): the
difference is then about 0 +- 0.026 (two placebo arms). MARGIN = 0.2 is 7.1 sd below the
measured effect and 7.7 sd above that null (none of the 31 came within 0.3 of it). Each
arm's processes must exit 0 on SIGINT.
"""

import numpy as np
import pytest

from rl_service.app.bench import learn
from rl_service.app.cli.main import build_parser

SMALL = ["learner.iterations=14", "learner.grpo.lr=1.0e-2", "fleet.num_sim_workers=1"]
HANG_S = 1200.0  # each arm's learner budget: not reached unless something hangs
MARGIN = 0.2  # GRPO minus placebo final success (module docstring)


def test_summary_by_hand():
    rows = [
        {"iteration": i + 1, "sr/probe": sr, "episodes": 10, "rollout_s": 1.0, "update_s": 0.5}
        for i, sr in enumerate([0.1, 0.2, 0.9, 0.9, 1.0, 0.9, 0.8])
    ]
    s = learn.summary(rows)
    assert s["iterations"] == 7 and s["sr"][0] == 0.1
    # final: mean of the last 5 = (0.9 + 0.9 + 1.0 + 0.9 + 0.8) / 5 = 0.9 over 50 episodes,
    # SE = sqrt(0.9 * 0.1 / 50) = 0.04243
    assert s["final_sr"] == pytest.approx(0.9)
    assert s["final_sr_se"] == pytest.approx(np.sqrt(0.09 / 50))
    # running means of 5: 0.62, 0.78, 0.90 -> the window ending at iteration 7 reaches 0.9
    assert s["reached_target"] == {"iteration": 7, "train_s": pytest.approx(10.5)}
    assert s["train_s_at_iteration"][:2] == [1.5, 3.0]
    assert learn.summary(rows[:4])["reached_target"] is None


def test_cli_parses_the_learn_bench():
    args = build_parser().parse_args(["bench", "learn", "--placebo", "--budget-s", "30"])
    assert args.which == "learn" and args.placebo and args.budget_s == 30.0


def test_grpo_beats_placebo_over_the_real_fleet(tmp_path):
    report = learn.run(None, SMALL, root=tmp_path, budget_s=HANG_S, progress=False, parallel=True)
    grpo, placebo = report["arms"]["grpo"], report["arms"]["placebo"]
    for arm in (grpo, placebo):
        assert arm["clean_shutdown"], arm["exit_codes"]
        assert arm["stopped_by"] == "iterations", arm["train_s"]  # not the hang guard
        assert arm["iterations"] == 14 and len(arm["sr"]) == 14
        assert all(n == 64 for n in arm["episodes"])
    assert report["chance_sr"] == 0.125
    diff = report["grpo_minus_placebo"]
    assert diff["final_sr"] >= MARGIN, (grpo["sr"], placebo["sr"])
    assert diff["final_sr"] == pytest.approx(grpo["final_sr"] - placebo["final_sr"])  # its parts
    assert report["placebo_within_band"], placebo["sr"]
    assert abs(placebo["final_sr"] - report["chance_sr"]) <= learn.PLACEBO_BAND  # its parts
