#!/usr/bin/env bash
# Issue 27 stage 2a (code: this worktree's commit): the pool of the DAgger checkpoint (900
# candidates over train scenes, K = 4 rollouts each, sim.randomize_camera as in training and
# evaluation), then the gradient probe at lr 0 (G 8, B 8, 12 iterations of fresh mixed groups):
# the noise scale, in-iteration and cross-iteration, that picks lr and iterations.
# Checkpoint and tokenizer: copied from /work/nav27 (stage1.sh, 32e0b80); hashes in hashes.txt.
set -euo pipefail
cd /work/nav27b
. .venv/bin/activate
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
C=deploy/configs/quickstart.yaml
R=runs/nav27
t() { local s=$(date +%s); "$@"; echo "$(date -u +%FT%TZ) stage $2: $(( $(date +%s) - s )) s ($(git rev-parse --short HEAD))" >> $R/times.txt; }
[ -f $R/pool.json ] || t navrl pool --config $C --checkpoint $R/sft.safetensors --tokenizer $R/data/rvq.safetensors \
    --out $R/pool.json --candidates 900 --k 4 --workers 3
[ -f $R/probe_g8.json ] || t navrl probe-grad --config $C --checkpoint $R/sft.safetensors --tokenizer $R/data/rvq.safetensors \
    --pool $R/pool.json --iterations 12 --lr 0 --seed 0 --out $R/probe_g8.json \
    --set learner.grpo.group_size=8 --set learner.grpo.batch_seeds=8
echo "$(date -u +%FT%TZ) stage2a done" >> $R/times.txt
