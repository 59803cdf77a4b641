#!/usr/bin/env bash
# Issue 29: a 30-minute soak with the learner's periodic full collection (leak2 6c08604 = main c0fc7e0's code),
# from the worktree /work/wt-leak2.
set -euo pipefail
cd /work/wt-leak2
. .venv/bin/activate
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
navrl bench soak --minutes 30 --root /work/runs29c/soak --out /work/runs29c/soak.json --json > /work/runs29c/soak.stdout
