"""Wall time per stage of the issue-27 trial (its folder in the pinned worktree), as JSON.

Training: the sum of each run's ``rollout_s + update_s + swap_wait_s`` over its
``metrics.jsonl``. Evaluation: the largest ``elapsed`` of the three family processes in the
trial's log, for the last attempt of each stage (an interrupted evaluation starts again).

    python docs/results/nav27/stage_times.py > docs/results/nav27/stage_times.json
"""

import json
import re
import sys
from pathlib import Path

ROOT = Path("/work/nav27c/runs/nav27")


def training(trial: Path) -> dict[str, float]:
    """Seconds of each training run, from its metrics rows."""
    out = {}
    for arm in ("grpo", "placebo"):
        for seed in (0, 1, 2):
            text = (trial / arm / f"seed{seed}" / "metrics.jsonl").read_text()
            rows = [json.loads(line) for line in text.splitlines() if line.strip()]
            keys = ("rollout_s", "update_s", "swap_wait_s")
            out[f"train {arm} seed {seed}"] = sum(r.get(k, 0.0) for r in rows for k in keys)
    return out


def evaluation(log: Path) -> dict[str, int | None]:
    """Seconds of each evaluation stage (its slowest family), from the progress lines."""
    stages: dict[str, list[dict[str, int]]] = {}
    stage = None
    for line in log.read_text().splitlines():
        if m := re.match(r"\[trial\] evaluating (.+) on", line):
            stage = m.group(1)
            stages.setdefault(stage, []).append({})
        elif (m := re.match(r"eval (\w+): .*elapsed (?:(\d+)m)?(\d+)s", line)) and stage:
            stages[stage][-1][m.group(1)] = int(m.group(2) or 0) * 60 + int(m.group(3))
    return {f"eval {k}": max(v[-1].values()) if v[-1] else None for k, v in stages.items()}


if __name__ == "__main__":
    times = {**training(ROOT / "trial"), **evaluation(ROOT / "stage2b.log")}
    json.dump(times, sys.stdout, indent=1)
