"""``navrl bench learn``: GRPO beats its placebo on the probe task over the real fleet.

The small version: both arms side by side, 14 iterations each of 8 seeds x 8 rollouts at
lr 1e-2 (the bench runs 150 at 3e-3; 1e-2 starts learning sooner and is unstable later).
Measured in this setting (two runs of 20 iterations over the fleet, four seeds in one
process): the GRPO arm's success left chance (~0.1) after 5-9 iterations and was 0.47-0.7
over iterations 10-14, while the placebo stayed at 0.03-0.3 per iteration (0.05-0.15 over
5). The test asks for a margin of 0.2 over the placebo (a standard error of the difference
is about 0.035 there), so a loop that loses the sign of the advantage, its pairing with the
tokens, or the weights on their way to the inference server fails it. Each arm's processes
must exit 0 on SIGINT.
"""

import numpy as np
import pytest

from rl_service.app.bench import learn
from rl_service.app.cli.main import build_parser

SMALL = ["learner.iterations=14", "learner.grpo.lr=1.0e-2", "fleet.num_sim_workers=1"]


def test_summary_by_hand():
    rows = [
        {"iteration": i + 1, "sr/probe": sr, "episodes": 10, "rollout_s": 1.0, "update_s": 0.5}
        for i, sr in enumerate([0.1, 0.2, 0.9, 0.9, 1.0, 0.9, 0.8])
    ]
    s = learn._summary(rows)
    assert s["iterations"] == 7 and s["sr"][0] == 0.1
    # final: mean of the last 5 = (0.9 + 0.9 + 1.0 + 0.9 + 0.8) / 5 = 0.9 over 50 episodes,
    # SE = sqrt(0.9 * 0.1 / 50) = 0.04243
    assert s["final_sr"] == pytest.approx(0.9)
    assert s["final_sr_se"] == pytest.approx(np.sqrt(0.09 / 50))
    # running means of 5: 0.62, 0.78, 0.90 -> the window ending at iteration 7 reaches 0.9
    assert s["reached_target"] == {"iteration": 7, "train_s": pytest.approx(10.5)}
    assert s["train_s_at_iteration"][:2] == [1.5, 3.0]
    assert learn._summary(rows[:4])["reached_target"] is None


def test_cli_parses_the_learn_bench():
    args = build_parser().parse_args(["bench", "learn", "--placebo", "--budget-s", "30"])
    assert args.which == "learn" and args.placebo and args.budget_s == 30.0


def test_grpo_beats_placebo_over_the_real_fleet(tmp_path):
    report = learn.run(None, SMALL, root=tmp_path, budget_s=150, progress=False, parallel=True)
    grpo, placebo = report["arms"]["grpo"], report["arms"]["placebo"]
    for arm in (grpo, placebo):
        assert arm["clean_shutdown"], arm["exit_codes"]
        assert arm["iterations"] == 14 and len(arm["sr"]) == 14
        assert all(n == 64 for n in arm["episodes"])
    assert report["chance_sr"] == 0.125
    margin = grpo["final_sr"] - placebo["final_sr"]
    assert margin >= 0.2, (grpo["sr"], placebo["sr"])
    assert report["grpo_minus_placebo"]["final_sr"] == pytest.approx(margin)
    assert abs(placebo["final_sr"] - report["chance_sr"]) <= learn.PLACEBO_BAND, placebo["sr"]
