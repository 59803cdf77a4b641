# navrl up deploy/configs/gpu_hf.yaml   (one GPU host: router, inference server, learner, workers)
#
# The GPU preset: a local Qwen3-VL-4B-Instruct folder (no hub: download it yourself and point
# policy.hf.path at it) served and trained in bf16 on CUDA with LoRA; simulator workers render
# on the CPU (MuJoCo EGL). Memory each process needs (estimates from the 4B shape, P = 4.44 B
# parameters, README "Bring your own Qwen3-VL"; not yet measured on a device):
#   inference server (bf16 weights + KV cache of a batch)  ~29 GB GPU
#   learner, LoRA (bf16 base + adapters + Adam on adapters + activations of B x G decisions)
#                                                             ~30 GB GPU
#   a simulator worker (one resident scene, no torch)          ~0.2 GB host RAM, 1 CPU core
# One 80 GB GPU holds a server and the learner together; with two GPUs give the learner
# CUDA_VISIBLE_DEVICES=0 and the server 1 (deploy/README.md, GPU placement). Before a run:
#   navrl sft / navrl pool with this config (see README), then fill fleet.sft_checkpoint,
#   fleet.tokenizer and fleet.pool below. The GPU tests: pytest -m gpu tests/test_gpu.py
policy:
  backend: hf
  hf:
    path: models/Qwen3-VL-4B-Instruct
    device: cuda
    dtype: bfloat16
    image_size: 224
    lora_rank: 16
    lora_alpha: 32.0
learner:
  grpo: {group_size: 8, batch_seeds: 32, lr: 1.0e-6}  # the paper's B 32 x G 8, lr 1e-6
fleet:
  num_sim_workers: 16
  num_infer_servers: 1
  run_dir: runs/gpu_hf
