#!/usr/bin/env bash
# Issue 29: the two-hour soak at main 0eb1d39, from the pinned worktree /work/run29
# (`git checkout --detach 0eb1d39`, `.venv/bin/pip install -e . --no-deps`), on the quiet
# 2-core machine (nothing else running but light editing), 23:15-01:14 UTC. The soak
# process's own CPU was logged beside it (soak_120min_benchcpu.log: epoch s, CPU ticks of
# 1/100 s, rows of metrics.jsonl, every 60 s). Kept: the report (soak_120min_0eb1d39.json.gz)
# and the metrics rows' work fields (soak_120min_0eb1d39_rows.jsonl.gz); the block table is
# `python docs/results/issue29/soak_blocks.py`.
set -euo pipefail
cd /work/run29
. .venv/bin/activate
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
mkdir -p /work/runs29e
navrl bench soak --minutes 120 --root /work/runs29e/soak --out /work/runs29e/soak.json --json > /work/runs29e/soak.stdout &
bench=$!
sleep 60
while kill -0 $bench 2>/dev/null; do
  echo "$(date +%s) $(awk '{print $14+$15}' /proc/$bench/stat) $(wc -l < /work/runs29e/soak/run/metrics.jsonl)"
  sleep 60
done > /work/runs29e/benchcpu.log
