# navrl up deploy/configs/two_host_a.yaml
#
# Host A of a two-host fleet (see deploy/README.md): router on all interfaces, learner,
# one inference server and two workers here; host B adds workers through its own router.
fleet:
  num_sim_workers: 2
  num_infer_servers: 1
  run_dir: runs/rl
  router: tcp/0.0.0.0:7447
  sft_checkpoint: runs/rl/sft.safetensors
  tokenizer: runs/rl/rvq.safetensors
  pool: runs/rl/pool.json
transport:
  connect: ["tcp/127.0.0.1:7447"]
