#!/usr/bin/env bash
# Issue 27 item 6: the full preset's SFT checkpoint (quickstart.yaml), step-defined so that
# the CPU load beside it changes only its wall time: SFT 6000 steps (what the 28-minute budget
# reached on an idle machine), then one DAgger round of 1700 steps (what its 8 minutes reached).
# Code: this worktree's commit (git -C /work/nav27 rev-parse HEAD). The expert data and the
# RVQ tokenizer were collected / fitted at 4a18821 (same collection code, before the
# restructuring moved it) and are reused here; their hashes are in hashes.txt.
# Every stage is skipped when its output exists, and SFT resumes from <out>.resume/: rerun to resume.
set -euo pipefail
cd /work/nav27
. .venv/bin/activate
export MUJOCO_GL=egl PYTHONUNBUFFERED=1
C=deploy/configs/quickstart.yaml
R=runs/nav27
t() { local s=$(date +%s); "$@"; echo "$(date -u +%FT%TZ) stage ${*: -1}: $(( $(date +%s) - s )) s ($(git rev-parse --short HEAD))" >> $R/times.txt; }
[ -f $R/data/.collected ] || { t navrl collect --config $C --out $R/data --workers 2 && touch $R/data/.collected; }
[ -f $R/data/rvq.safetensors ] || t navrl fit-tokenizer --config $C --data $R/data --out $R/data/rvq.safetensors
[ -f $R/sft_r0.safetensors ] || t navrl sft --config $C --data $R/data --tokenizer $R/data/rvq.safetensors \
    --out $R/sft_r0.safetensors --set learner.sft.dagger_rounds=0 --set learner.sft.max_steps=6000 \
    --set learner.sft.time_budget_min=6000
[ -f $R/sft.safetensors ] || t navrl sft --config $C --data $R/data --tokenizer $R/data/rvq.safetensors \
    --init $R/sft_r0.safetensors --out $R/sft.safetensors --workers 3 --set learner.sft.dagger_rounds=1 \
    --set learner.sft.max_steps=1700 --set learner.sft.dagger_budget_min=6000
sha256sum $R/sft_r0.safetensors $R/sft.safetensors $R/data/rvq.safetensors > $R/hashes.txt
echo "$(date -u +%FT%TZ) stage1 done" >> $R/times.txt
