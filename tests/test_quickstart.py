"""``navrl quickstart`` end to end on the tiny preset: every stage, the fleet, the probe, the table.

The test checks that the stages run, the table reads, and that the output a user sees
(stderr, not a terminal) has no warnings and no carriage-return runs. A second run finds
every output in place, keeps it, and prints the JSON (``--json``). The default run leaves
the probe out (``--probe-iterations 0``: the same ``run_small`` that
``tests/test_bench_learn.py`` runs in the default suite, where the separation of GRPO from
the placebo is checked); the ``slow`` run adds it at 3 iterations per arm (the default, 12,
is what separates the arms) with its table rows, plot and report.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from rl_service.net.transport import free_port

STAGES = ["collect", "tokenizer", "sft", "pool", "eval sft", "grpo", "eval rl", "probe"]


def _quickstart(run, probe: int, *extra: str) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-m", "rl_service.app.cli", "quickstart", "--eval-episodes", "1"]
    argv += ["--config", "deploy/configs/quickstart_tiny.yaml", "--set", f"fleet.run_dir={run}"]
    argv += ["--set", f"fleet.router=tcp/127.0.0.1:{free_port()}", "--probe-iterations", str(probe)]
    argv += ["--set", "learner.sft.time_budget_min=0.1"]  # 6 s of SFT, not the config's 18
    env = {k: v for k, v in os.environ.items() if k != "NAVRL_FLEET_KEY"}
    return subprocess.run([*argv, *extra], env=env, capture_output=True, text=True, timeout=420)


@pytest.mark.parametrize("probe", [0, pytest.param(3, marks=pytest.mark.slow)])
def test_tiny_quickstart_runs_every_stage_and_ends_in_a_table(tmp_path, probe: int):
    run = tmp_path / "qs"
    stages = STAGES if probe else STAGES[:-1]
    done = _quickstart(run, probe)
    assert done.returncode == 0, done.stderr[-3000:]
    # what reaches the user: no warning, and one line per progress update (no '\r' runs)
    assert "Warning" not in done.stderr and "warning" not in done.stderr, done.stderr[-3000:]
    assert "\r" not in done.stderr and "\r" not in done.stdout
    sft_lines = [x for x in done.stderr.splitlines() if x.startswith("sft ")]
    assert sft_lines and all(x.count("of the time budget") == 1 for x in sft_lines), sft_lines

    lines = done.stdout.splitlines()
    assert lines[0].startswith(f"navrl quickstart: {run} (")
    header = next(
        i for i, x in enumerate(lines) if x.split() == ["stage", "time", "produced", "files"]
    )
    rows = lines[header + 1 : header + 1 + len(stages)]
    for stage, row in zip(stages, rows, strict=True):
        assert row.startswith(stage + " "), (stage, row)
        assert row.split()[len(stage.split())] != "kept", row  # each stage ran this time
    assert str(run / "sft.safetensors") in rows[2]
    assert "SR vln " in rows[4] and "1 iteration of 2 x 2 rollouts" in rows[5]
    assert f"json: {run / 'quickstart.json'} " in done.stdout
    summary = json.loads((run / "quickstart.json").read_text())
    assert [s["stage"] for s in summary["stages"]] == stages
    assert all(s["seconds"] > 0 for s in summary["stages"])
    if probe:
        _check_probe(run, lines, rows, summary)
    else:
        assert summary["probe"] is None and not (run / "probe").exists()
        assert not any(x.startswith("probe success, ") for x in lines), done.stdout

    for key in ("before_sr", "after_sr"):
        assert set(summary[key]) == {"vln", "objectnav", "tracking"}
        assert all(0.0 <= v <= 1.0 for v in summary[key].values())
    for stage in (
        "data/rvq.safetensors",
        "sft.safetensors",
        "pool.json",
        "eval_sft/eval.md",
        "eval_rl/eval.md",
        "policy_latest.safetensors",
        "reward.png",
        "grad_snr.png",
    ):
        assert (run / stage).is_file(), stage  # fmt: skip
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1] and rows[0]["episodes"] == 4  # 2 seeds x 2
    progress = [x for x in done.stderr.splitlines() if "] iteration " in x]
    assert progress == [
        f"[quickstart] iteration 1/1: reward {rows[0]['reward_mean']:.3f}, KL {rows[0]['kl']:.4f}"
    ]  # one line per iteration, when it lands
    noise = summary["gradient_noise"]  # two groups: one pair of group gradients
    assert noise["iterations"] == 1 and noise["batch_seeds"] == 2
    assert noise["signal_mean"] == rows[0]["grad_signal"] and noise["noise_mean"] > 0
    log = (run / "logs" / "supervisord.log").read_text()
    assert "stopped: router (exit status 0)" in log, log[-2000:]  # the fleet was stopped
    pid = int((run / "supervisord.pid").read_text()) if (run / "supervisord.pid").exists() else 0
    if pid:
        assert not os.path.exists(f"/proc/{pid}"), "supervisord still running"

    again = _quickstart(run, probe, "--json")  # everything in place: kept, and the JSON on stdout
    assert again.returncode == 0, again.stderr[-3000:]
    second = json.loads(again.stdout)
    assert second == json.loads((run / "quickstart.json").read_text())
    assert [s["stage"] for s in second["stages"]] == stages
    kept = [s["stage"] for s in second["stages"] if s["seconds"] is None]
    assert kept == stages, second["stages"]
    assert second["probe"] == summary["probe"] and second["after_sr"] == summary["after_sr"]


def _check_probe(run, lines: list[str], rows: list[str], summary: dict) -> None:
    """The probe's table rows, verdict, plot and report (3 iterations per arm)."""
    assert str(run / "probe") in rows[7]
    probe_at = next(i for i, x in enumerate(lines) if x.startswith("probe success, "))
    assert lines[probe_at] == "probe success, 3 iterations per arm (chance 0.125)"
    assert lines[probe_at + 1].split()[:3] == ["arm", "before", "(iteration"]
    for arm, line in zip(("GRPO", "placebo"), lines[probe_at + 2 : probe_at + 4], strict=True):
        words = line.split()
        assert words[0] == arm and 0 <= float(words[1]) <= 1 and 0 <= float(words[2]) <= 1
    verdict = lines[probe_at + 4].strip()
    assert verdict.startswith(("RL works: ", "not separated: ")), verdict
    assert f"learning curve: {run / 'probe.png'} " in "\n".join(lines)
    probe = summary["probe"]
    assert probe["iterations"] == 3 and set(probe["arms"]) == {"grpo", "placebo"}
    for arm in probe["arms"].values():
        assert len(arm["sr"]) == 3 and arm["clean_shutdown"]
    assert (run / "probe.png").is_file() and (run / "probe" / "report.json").is_file()
