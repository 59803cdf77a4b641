# navrl up deploy/configs/multihost_a.yaml --iterations 20
#
# Host A (10.77.0.1) of a two-host fleet over plain tcp (deploy/README.md, "Two or more
# machines"): this host's router, the learner, the inference server and one simulator worker
# (a worker here keeps the fleet rolling out while host B is unreachable). Host B
# (multihost_b.yaml) adds workers through its own router, connected to this one.
# `navrl up` makes the fleet key (runs/multihost_a/fleet.key) and the run id
# (runs/multihost_a/run_id) that host B needs. tests/test_multihost.py runs this file and
# multihost_b.yaml in two network namespaces.
#
# Tiny sizes (the tiny policy, 2 seeds x 2 rollouts of 6 decisions per iteration), as
# fleet_tiny.yaml: its three inputs are what the tiny quickstart writes on this host
# (navrl quickstart --config deploy/configs/quickstart_tiny.yaml --eval-episodes 2). For a
# real run keep the fleet and transport sections and take every other one from the config
# that trained your checkpoint; every section but fleet and transport must be the same on
# every host.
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
  request_timeout_s: 10.0  # s: a worker cut off from the inference server fails its job after this
learner:
  checkpoint_every: 1
  grpo:
    group_size: 2
    batch_seeds: 2
    decisions_per_episode: 4
fleet:
  host: hosta  # program names and process ids hosta-infer0, hosta-worker0, hosta-learner
  roles: [router, infer, workers, learner]
  num_sim_workers: 1
  num_infer_servers: 1
  run_dir: runs/multihost_a
  router: tcp/10.77.0.1:7447  # this host's router: host B's router connects here (open 7447/tcp)
  sft_checkpoint: runs/qs_tiny/sft.safetensors  # the tiny quickstart's outputs
  tokenizer: runs/qs_tiny/data/rvq.safetensors  # host B gets a copy of this one
  pool: runs/qs_tiny/pool.json
transport:
  connect: [tcp/10.77.0.1:7447]  # navrl status on this host
  announce_every_s: 1.0  # s
  member_timeout_s: 5.0  # s: a worker of a cut-off host stops being a member after this
