"""``navrl bench learn --max-staleness ... --seeds N``: the arms' order and settings, the table
over seeds (means, SEs and paired ratios by hand), and the CPU accounting from ``/proc``."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import pytest

from rl_service.app.bench.cpu import CpuMeter, group_of, machine_cpu_s, process_cpu_s
from rl_service.app.bench.staleness import arm_names, arm_settings, seeds_table
from rl_service.app.cli.main import build_parser


def test_seeds_rotate_the_order_of_the_etas():
    got = arm_names(("grpo", "placebo"), (0, 1, 2), seeds=3)
    s = [n for n in got if n.startswith("grpo")]
    assert s == [
        *("grpo-eta0-s0", "grpo-eta1-s0", "grpo-eta2-s0"),
        *("grpo-eta1-s1", "grpo-eta2-s1", "grpo-eta0-s1"),
        *("grpo-eta2-s2", "grpo-eta0-s2", "grpo-eta1-s2"),
    ]
    assert got[:2] == ("grpo-eta0-s0", "placebo-eta0-s0")  # each GRPO arm before its placebo
    assert len(got) == 18
    one = arm_names(("grpo", "placebo"), (0, 1, 2), seeds=3, placebo_seeds=1)
    assert [n for n in one if n.startswith("placebo")] == [
        "placebo-eta0-s0", "placebo-eta1-s0", "placebo-eta2-s0"
    ]  # fmt: skip
    assert arm_names(("grpo", "placebo"), (0, 1)) == (
        "grpo-eta0", "placebo-eta0", "grpo-eta1", "placebo-eta1"
    )  # fmt: skip
    with pytest.raises(ValueError, match="--placebo-seeds: expected 0..3"):
        arm_names(("grpo",), (0, 1), seeds=3, placebo_seeds=4)
    with pytest.raises(ValueError, match="each value once"):
        arm_names(("grpo",), (0, 0), seeds=2)
    with pytest.raises(ValueError, match="at least 1"):
        arm_names(("grpo",), (0,), seeds=0)


def test_an_arms_name_is_its_settings():
    assert arm_settings("placebo-eta2-s1") == [
        "learner.grpo.placebo=true", "learner.max_staleness=2", "learner.seed=1"
    ]  # fmt: skip
    assert arm_settings("grpo-eta1") == ["learner.grpo.placebo=false", "learner.max_staleness=1"]
    assert arm_settings("grpo") == ["learner.grpo.placebo=false"]
    with pytest.raises(ValueError, match="expected <grpo|placebo>"):
        arm_settings("grpo-eta1-seed2")


def _arm(t_target, final, busy=0.5, cores=None):
    return {
        "reached_target": {"iteration": 40, "train_s": t_target} if t_target else None,
        "final_sr": final,
        "final_sr_se": 0.01,
        "train_s": 100.0,
        "iterations": 60,
        "learner_busy_fraction_mean": busy,
        "update_s_mean": 0.7,
        "cpu": {"cores": cores or {"learner": 0.5, "workers": 1.0}},
    }


def test_seeds_table_by_hand():
    arms = {
        "grpo-eta0-s0": _arm(50.0, 0.96, cores={"learner": 0.4, "workers": 1.0}),
        "grpo-eta1-s0": _arm(40.0, 0.94, cores={"learner": 0.6, "workers": 1.2}),
        "grpo-eta0-s1": _arm(60.0, 0.90),
        "grpo-eta1-s1": _arm(60.0, 0.92),
        "grpo-eta0-s2": _arm(80.0, 0.98),
        "grpo-eta1-s2": _arm(None, 0.70),  # never reached 90%: out of its ratio
        "placebo-eta0-s0": {"final_sr": 0.10, "final_sr_se": 0.02},
        "placebo-eta1-s0": {"final_sr": 0.30, "final_sr_se": 0.02},  # 0.175 off chance
    }
    t = seeds_table(arms, (0, 1), 3)
    e0, e1 = t["eta0"], t["eta1"]
    # eta 0 times 50, 60, 80: mean 63.33, sd sqrt(((-13.33)^2 + (-3.33)^2 + 16.67^2) / 2)
    # = sqrt(233.33) = 15.275, SE 15.275 / sqrt(3) = 8.819
    assert e0["time_to_target_s"]["mean"] == pytest.approx(190 / 3)
    assert e0["time_to_target_s"]["se"] == pytest.approx(math.sqrt(700 / 3) / math.sqrt(3))
    assert e1["time_to_target_s"]["n"] == 2  # seed 2 did not reach it
    # paired ratios: seed 0 40/50 = 0.8, seed 1 60/60 = 1.0 (seed 2 has none): mean 0.9,
    # sd sqrt((0.01 + 0.01) / 1) = 0.1414, SE 0.1414 / sqrt(2) = 0.1
    r = e1["time_to_target_vs_first"]
    assert r["mean"] == pytest.approx(0.9) and r["se"] == pytest.approx(0.1) and r["n"] == 2
    assert e1["time_to_target_ratio_of_means"] == pytest.approx(50.0 / (190 / 3))
    # final differences: -0.02, +0.02, -0.28: mean -0.0933
    assert e1["final_sr_minus_first"]["mean"] == pytest.approx(-0.28 / 3)
    assert e1["final_sr_minus_first"]["n"] == 3
    assert e0["cores"]["learner"]["mean"] == pytest.approx((0.4 + 0.5 + 0.5) / 3)
    assert e1["cores"]["workers"]["mean"] == pytest.approx((1.2 + 1.0 + 1.0) / 3)
    # one placebo seed: its value, no SE; eta 1's is 0.175 from chance 0.125 > the band 0.15
    assert e0["placebo_final_sr"] == {"mean": 0.10, "se": None, "n": 1}
    assert e0["placebo_within_band"] and not e1["placebo_within_band"]
    assert t["per_seed"]["s1"]["eta1"]["time_to_target_vs_first"] == pytest.approx(1.0)


def test_cpu_meter_counts_a_busy_child_and_leaves_an_idle_one_near_zero():
    assert group_of("worker3") == "workers" and group_of("infer0") == "server"
    assert group_of("learner") == "learner"
    # spins 0.5 s of CPU once told (a line on stdin), then sleeps: what it uses between the
    # two marks is that 0.5 s, however loaded the machine is
    spin = "import sys, time\nsys.stdin.readline()\nt = time.process_time()\n"
    spin += "while time.process_time() - t < 0.5: pass\nprint(flush=True)\ntime.sleep(60)\n"
    busy = subprocess.Popen(
        [sys.executable, "-c", spin], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    pids = {"learner": busy.pid, "router": idle.pid}
    meter = CpuMeter()
    try:
        time.sleep(0.5)  # both past their start-up (not asserted on: a margin only)
        meter.tick(pids, 0, time.perf_counter())
        meter.tick(pids, 1, time.perf_counter())  # the first mark: 1 iteration written
        busy.stdin.write("go\n")
        busy.stdin.flush()
        busy.stdout.readline()  # it has spun
        meter.tick(pids, 3, time.perf_counter())  # the last mark
    finally:
        busy.kill()
        idle.kill()
        busy.wait()
        idle.wait()
    w = meter.window()
    assert w["window_iterations"] == 2  # the rows written between the two marks
    assert 0.49 <= w["cpu_s"]["learner"] <= 1.0  # 0.5 s spun (ticks of 10 ms) and its print
    assert w["cpu_s"]["router"] < 0.1  # asleep
    assert w["cpu_s"]["arm"] == pytest.approx(w["cpu_s"]["learner"] + w["cpu_s"]["router"])
    assert w["cpu_s_per_iteration"]["learner"] == pytest.approx(w["cpu_s"]["learner"] / 2)
    assert w["cores"]["learner"] == pytest.approx(w["cpu_s"]["learner"] / w["window_s"])
    busy_s, total_s = machine_cpu_s()
    assert 0 < busy_s <= total_s
    assert w["machine_cores"] == os.cpu_count() and "machine_busy_cores" in w
    assert process_cpu_s(busy.pid) is None  # gone (reaped)


def test_cli_parses_seeds():
    args = build_parser().parse_args(
        ["bench", "learn", "--max-staleness", "0,1,2", "--seeds", "3", "--placebo-seeds", "1"]
    )
    assert args.max_staleness == (0, 1, 2) and args.seeds == 3 and args.placebo_seeds == 1
