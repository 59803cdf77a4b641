# navrl up deploy/configs/multihost_b.yaml --set transport.run_id=$(cat hosta.run_id) --set transport.learner_public_key=$(cat hosta.learner.pub)
#
# Host B (10.77.0.2) of a two-host fleet over plain tcp (deploy/README.md, "Two or more
# machines"): a router connected to host A's (multihost_a.yaml) and two simulator workers
# connected to it. No learner, no inference server, no checkpoint, no pool here: the workers
# need the RVQ tokenizer only, the fleet key and host A's run id, all copied from host A
# (runs/qs_tiny/data/rvq.safetensors and runs/multihost_a/fleet.key into runs/multihost_b/,
# runs/multihost_a/run_id as hosta.run_id): every message's MAC binds key and run id; and
# host A's learner public key (runs/multihost_a/learner.pub as hosta.learner.pub): the
# workers run only jobs the learner's own key pair signed.
# Every section but fleet and transport must be the same as host A's.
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
  request_timeout_s: 10.0  # s
learner:
  checkpoint_every: 1
  grpo:
    group_size: 2
    batch_seeds: 2
    decisions_per_episode: 4
fleet:
  host: hostb  # program names and process ids hostb-worker0, hostb-worker1
  roles: [router, workers]
  num_sim_workers: 2
  run_dir: runs/multihost_b
  router: tcp/127.0.0.1:7447  # this host's router, for its own workers only: nothing inbound
  router_connect: [tcp/10.77.0.1:7447]  # host A's router
  tokenizer: runs/multihost_b/rvq.safetensors  # copied from host A
transport:
  connect: [tcp/127.0.0.1:7447]  # navrl status on this host
  announce_every_s: 1.0  # s
  member_timeout_s: 5.0  # s
