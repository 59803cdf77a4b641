#!/usr/bin/env bash
# Issue 26: the seed-replicated staleness bench and its off_policy=none control, at main
# aded3d1, from the pinned worktree /work/run29 (`git checkout --detach aded3d1`,
# `.venv/bin/pip install -e . --no-deps`), one after the other on the quiet 2-core machine.
set -euo pipefail
cd /work/run29
. .venv/bin/activate
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
mkdir -p /work/runs26
navrl bench learn --max-staleness 0,1,2 --seeds 3 --placebo-seeds 1 --set learner.iterations=60 \
    --budget-s 400 --root /work/runs26/seeds3 --out /work/runs26/seeds3_aded3d1.json --json \
    > /work/runs26/seeds3.log 2>&1
navrl bench learn --max-staleness 1 --seeds 3 --placebo-seeds 0 --set learner.iterations=60 \
    --set learner.grpo.off_policy=none --budget-s 400 --root /work/runs26/none \
    --out /work/runs26/eta1_none_aded3d1.json --json > /work/runs26/none.log 2>&1
# the diagnostics, run after the issue-29 soak (21:52-22:08 UTC)
navrl bench learn --max-staleness 1 --seeds 3 --placebo-seeds 0 --set learner.iterations=60 \
    --set learner.grpo.behaviour_cap=1e9 --budget-s 400 --root /work/runs26/nocap \
    --out /work/runs26/eta1_nocap_aded3d1.json --json > /work/runs26/nocap.log 2>&1
navrl bench learn --max-staleness 0 --seeds 3 --placebo-seeds 0 --set learner.iterations=60 \
    --set learner.grpo.lr=1.5e-3 --budget-s 400 --root /work/runs26/lrhalf \
    --out /work/runs26/eta0_lr1.5e-3_aded3d1.json --json > /work/runs26/lrhalf.log 2>&1
