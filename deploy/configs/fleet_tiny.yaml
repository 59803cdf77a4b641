# navrl up deploy/configs/fleet_tiny.yaml --iterations 1
#
# A tiny fleet on one machine (router, 1 inference server, 2 simulator workers, learner) for a
# smoke test: tiny policy, 2 seeds x 2 rollouts per iteration, 6-decision episodes. The paths
# under fleet: must exist (the end-to-end test writes them into its run folder).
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
  sft_checkpoint: runs/fleet_tiny/sft.safetensors
  tokenizer: runs/fleet_tiny/rvq.safetensors
  pool: runs/fleet_tiny/pool.json
