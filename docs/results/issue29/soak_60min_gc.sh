#!/usr/bin/env bash
# Issue 29: the hour's soak at main aded3d1 (the learner's periodic full collection, c0fc7e0),
# from the pinned worktree /work/run29 (`git checkout --detach aded3d1`,
# `.venv/bin/pip install -e . --no-deps`), on the quiet 2-core machine (nothing else running
# but light editing).
set -euo pipefail
cd /work/run29
. .venv/bin/activate
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
mkdir -p /work/runs29d
navrl bench soak --minutes 60 --root /work/runs29d/soak --out /work/runs29d/soak.json --json > /work/runs29d/soak.stdout
