# navrl quickstart --config deploy/configs/quickstart_tiny.yaml --eval-episodes 2
#
# The whole quickstart pipeline in a few minutes (a smoke run, not a result): tiny policy,
# a handful of expert episodes, 20 s of SFT, a 6-entry pool, one GRPO iteration of 2 x 2
# rollouts over the fleet, 8-decision episodes.
policy: {preset: tiny}
rvq: {codebook_size: 16, kmeans_iters: 5, refine_rounds: 1}
tokens: {codebook_size: 16}
sim: {max_steps: 8}
rewards: {vln: {t0: 8}}
learner:
  iterations: 1
  checkpoint_every: 1
  grpo: {group_size: 2, batch_seeds: 2, decisions_per_episode: 4}
  pool: {candidates: 6, rollouts_per_candidate: 4}
  # cluster_cap: 16 L0 codes cannot each stay under the paper's 5% (that needs 20 codes);
  # 0.125 is twice the uniform share of 16 and holds with 8 or more codes in use
  sft: {episodes_per_task: 6, train_scenes: 4, time_budget_min: 0.3, batch_size: 8,
        cluster_cap: 0.125}
fleet:
  num_sim_workers: 2
  num_infer_servers: 1
  run_dir: runs/qs_tiny
  router: tcp/127.0.0.1:7457
