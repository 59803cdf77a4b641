#!/usr/bin/env bash
# Issue 27 stage 2b (code: this worktree's commit, git -C /work/nav27c rev-parse HEAD): the trial.
# Checkpoint: runs/nav27/sft.safetensors (stage1.sh: 6000 SFT steps + one DAgger round of 1700),
# pool: runs/nav27/pool.json (stage2a.sh: 900 train candidates, K 4), hashes in hashes.txt.
# Chosen before the run from the lr-0 probes (probe_g8/g4/never.json, stage2a*.sh):
#   G 8 (the paper's; G 4 vs 8 noise scales not distinguishable, G 8 has more groups with mixed
#   outcomes), B 16 groups x 30 iterations = 480 groups per run (noise scale point estimates
#   105 in-iteration / 410 cross-iteration groups at G 8: expected accumulated signal-to-noise
#   sqrt(480 / B_noise) = 1.1 to 2.1), lr 1e-5 (the preset's), pool shares mixed 0.9, never 0.1,
#   always 0 (the never bin's signal 0.015 +- 0.115 against the same noise 20 per group).
# What counts as a gain (issue 27): sampled GRPO - placebo above 2 SE (training-seed variance
# included) in SR or terminal reward, overall or in one family, and sampled GRPO - SFT >= +3 SR
# points overall. Rerun this script to resume: every stage resumes.
set -euo pipefail
cd /work/nav27c
. .venv/bin/activate
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
R=runs/nav27
s=$(date +%s)
navrl trial --config deploy/configs/quickstart.yaml --checkpoint $R/sft.safetensors \
    --tokenizer $R/data/rvq.safetensors --pool $R/pool.json --out $R/trial \
    --episodes 200 --samples 4 --scenes 25 --workers 3 --train-seeds 3 \
    --set learner.grpo.group_size=8 --set learner.grpo.batch_seeds=16 --set learner.iterations=30 \
    --set learner.grpo.lr=1.0e-5 --set learner.pool.share_mixed=0.9 --set learner.pool.share_never=0.1 \
    --set learner.pool.share_always=0.0 --set fleet.router=tcp/127.0.0.1:7611
echo "$(date -u +%FT%TZ) stage trial: $(( $(date +%s) - s )) s ($(git rev-parse --short HEAD))" >> $R/times.txt
