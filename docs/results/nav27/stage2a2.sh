#!/usr/bin/env bash
# Issue 27 stage 2a, second part: the probes that pick G and the bins' shares (lr 0, fresh groups):
# G 4 on the mixed bin (against G 8 of stage2a.sh: the noise scale in episodes decides G), and
# G 8 on the never bin (its signal and noise decide share_never).
set -euo pipefail
cd /work/nav27b
. .venv/bin/activate
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
C=deploy/configs/quickstart.yaml
R=runs/nav27
t() { local s=$(date +%s); "$@"; echo "$(date -u +%FT%TZ) stage $2: $(( $(date +%s) - s )) s ($(git rev-parse --short HEAD))" >> $R/times.txt; }
while [ ! -f $R/probe_g8.json ]; do sleep 20; done
[ -f $R/probe_g4.json ] || t navrl probe-grad --config $C --checkpoint $R/sft.safetensors --tokenizer $R/data/rvq.safetensors \
    --pool $R/pool.json --iterations 12 --lr 0 --seed 1 --out $R/probe_g4.json \
    --set learner.grpo.group_size=4 --set learner.grpo.batch_seeds=8
[ -f $R/probe_never.json ] || t navrl probe-grad --config $C --checkpoint $R/sft.safetensors --tokenizer $R/data/rvq.safetensors \
    --pool $R/pool.json --iterations 8 --lr 0 --seed 2 --bins never --out $R/probe_never.json \
    --set learner.grpo.group_size=8 --set learner.grpo.batch_seeds=8
echo "$(date -u +%FT%TZ) stage2a2 done" >> $R/times.txt
