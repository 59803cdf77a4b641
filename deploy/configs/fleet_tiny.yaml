# navrl up deploy/configs/fleet_tiny.yaml --iterations 1
#
# A tiny fleet on one machine (router, 1 inference server, 2 simulator workers, learner) for a
# smoke test: tiny policy, 2 seeds x 2 rollouts per iteration, 6-decision episodes. Its three
# input files are what the tiny quickstart writes, so after
#   navrl quickstart --config deploy/configs/quickstart_tiny.yaml --eval-episodes 2
# the command above starts it (it checks them first); `navrl status --config
# deploy/configs/fleet_tiny.yaml` shows it, `navrl down runs/fleet_tiny` stops it.
policy:
  preset: tiny
rvq:
  codebook_size: 16
tokens:
  codebook_size: 16
sim:
  max_steps: 6
rewards:
  vln:
    t0: 6
inference:
  max_wait_ms: 2.0
learner:
  checkpoint_every: 1
  grpo:
    group_size: 2
    batch_seeds: 2
    decisions_per_episode: 4
fleet:
  num_sim_workers: 2
  num_infer_servers: 1
  run_dir: runs/fleet_tiny
  router: tcp/127.0.0.1:7447
  sft_checkpoint: runs/qs_tiny/sft.safetensors  # navrl quickstart --config quickstart_tiny.yaml
  tokenizer: runs/qs_tiny/data/rvq.safetensors  # writes these three into its run_dir
  pool: runs/qs_tiny/pool.json
