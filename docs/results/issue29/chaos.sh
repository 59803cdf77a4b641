#!/usr/bin/env bash
# Issue 29: the 20-minute chaos run, seed 0, from the pinned worktree /work/run29.
set -euo pipefail
cd /work/run29
. .venv/bin/activate
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
navrl bench chaos --minutes 20 --seed 0 --root /work/runs29/chaos --out /work/runs29/chaos.json --json > /work/runs29/chaos.stdout
