#!/usr/bin/env bash
# Issue 29: the 60-minute soak rerun at 0d4f584 (new report: second-half slopes, series), from the
# pinned worktree /work/run29 (git rev-parse HEAD there).
set -euo pipefail
cd /work/run29
. .venv/bin/activate
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
navrl bench soak --minutes 60 --root /work/runs29b/soak --out /work/runs29b/soak.json --json > /work/runs29b/soak.stdout
