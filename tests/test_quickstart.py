"""``navrl quickstart`` end to end on the tiny preset: every stage, the fleet, the report."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from rl_service.net.transport import free_port


def test_tiny_quickstart_runs_every_stage_and_reports(tmp_path):
    run = tmp_path / "qs"
    argv = [sys.executable, "-m", "rl_service.app.cli", "quickstart", "--eval-episodes", "1"]
    argv += ["--config", "deploy/configs/quickstart_tiny.yaml", "--set", f"fleet.run_dir={run}"]
    argv += ["--set", f"fleet.router=tcp/127.0.0.1:{free_port()}"]
    env = {k: v for k, v in os.environ.items() if k != "NAVRL_FLEET_KEY"}
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout)
    assert summary == json.loads((run / "quickstart.json").read_text())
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
