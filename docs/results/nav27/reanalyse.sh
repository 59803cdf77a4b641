#!/usr/bin/env bash
# After the trial: re-read its stages with main's analysis (every stage is done, so nothing is
# trained or evaluated again: trial.json / trial.md / plots are rewritten), then copy to docs.
set -euo pipefail
cd /work/nav27c
export MUJOCO_GL=egl
R=runs/nav27
/work/main/.venv/bin/navrl trial --config deploy/configs/quickstart.yaml --checkpoint $R/sft.safetensors \
    --tokenizer $R/data/rvq.safetensors --pool $R/pool.json --out $R/trial \
    --episodes 200 --samples 4 --scenes 25 --workers 3 --train-seeds 3 \
    --set learner.grpo.group_size=8 --set learner.grpo.batch_seeds=16 --set learner.iterations=30 \
    --set learner.grpo.lr=1.0e-5 --set learner.pool.share_mixed=0.9 --set learner.pool.share_never=0.1 \
    --set learner.pool.share_always=0.0 --set fleet.router=tcp/127.0.0.1:7611 > $R/trial/reanalyse.json 2> $R/trial/reanalyse.log
D=/work/main/docs/results/nav27
T=$R/trial
cp $T/trial.md $T/trial.json $T/reward.png $T/sr.png $D/
mkdir -p $D/runs
for arm in grpo placebo; do for s in 0 1 2; do
  cp $T/$arm/seed$s/metrics.jsonl $D/runs/${arm}_seed${s}_metrics.jsonl
  for m in greedy sampled4; do
    cp $T/eval/$arm/seed$s/$m/eval.md $D/runs/eval_${arm}_seed${s}_${m}.md
    cp $T/eval/$arm/seed$s/$m/eval.json $D/runs/eval_${arm}_seed${s}_${m}.json
  done
  sha256sum $T/$arm/seed$s/policy_latest.safetensors
done; done > $D/runs/checkpoints.sha256
cp $R/stage2b.log $D/runs/stage2b.log
cp $R/times.txt $D/times.txt
echo done
