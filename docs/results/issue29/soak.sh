#!/usr/bin/env bash
# Issue 29: the 60-minute soak, from the pinned worktree /work/run29 (git rev-parse HEAD there).
set -euo pipefail
cd /work/run29
. .venv/bin/activate
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
navrl bench soak --minutes 60 --root /work/runs29/soak --out /work/runs29/soak.json --json > /work/runs29/soak.stdout
