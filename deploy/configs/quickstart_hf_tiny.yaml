# navrl quickstart --config deploy/configs/quickstart_hf_tiny.yaml --eval-episodes 2
#
# The whole pipeline with the Hugging Face backend in a few minutes (a smoke run, not a
# result): SFT, pool, one GRPO iteration over the fleet, eval, all on a tiny random Qwen3-VL
# (2 layers, width 32, LoRA rank 4) that `policy.hf.tiny: true` builds at policy.hf.path the
# first time (no download). For a real model point policy.hf.path at a local Qwen3-VL folder,
# drop `tiny`, and set device / dtype / image_size (see README).
policy:
  backend: hf
  hf:
    path: runs/qs_hf_tiny/base
    tiny: true
    device: cpu
    dtype: float32
    image_size: 32
    lora_rank: 4
    lora_alpha: 8.0
rvq: {codebook_size: 16, kmeans_iters: 5, refine_rounds: 1}
tokens: {codebook_size: 16}
history: {max_frames: 4}
sim: {max_steps: 8, image_width: 32, image_height: 32}
rewards: {vln: {t0: 8}}
learner:
  iterations: 1
  checkpoint_every: 1
  grpo: {group_size: 2, batch_seeds: 2, decisions_per_episode: 4, lr: 1.0e-4}
  pool: {candidates: 6, rollouts_per_candidate: 2}
  sft: {episodes_per_task: 6, train_scenes: 4, time_budget_min: 0.3, batch_size: 8, lr: 1.0e-3}
fleet:
  num_sim_workers: 2
  num_infer_servers: 1
  run_dir: runs/qs_hf_tiny
  router: tcp/127.0.0.1:7467
