"""Wall time per stage of the issue-27 trial: training from metrics.jsonl, evaluation from the log."""
import json, re, sys
from pathlib import Path
T = Path("/work/nav27c/runs/nav27/trial")
out = {}
for arm in ("grpo", "placebo"):
    for s in (0, 1, 2):
        rows = [json.loads(l) for l in (T / arm / f"seed{s}" / "metrics.jsonl").read_text().splitlines() if l.strip()]
        out[f"train {arm} seed {s}"] = sum(r.get("rollout_s", 0) + r.get("update_s", 0) + r.get("swap_wait_s", 0) for r in rows)
stage = None
ev = {}
for line in Path("/work/nav27c/runs/nav27/stage2b.log").read_text().splitlines():
    m = re.match(r"\[trial\] evaluating (.+) on", line)
    if m:
        stage = m.group(1); ev.setdefault(stage, []).append({})
        continue
    m = re.match(r"eval (\w+): .*elapsed (?:(\d+)m)?(\d+)s", line)
    if m and stage:
        ev[stage][-1][m.group(1)] = int(m.group(2) or 0) * 60 + int(m.group(3))
for k, tries in ev.items():
    last = tries[-1]
    out[f"eval {k}"] = max(last.values()) if last else None
json.dump(out, sys.stdout, indent=1)
