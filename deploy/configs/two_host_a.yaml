# navrl up deploy/configs/two_host_a.yaml
#
# Host A (10.0.0.1) of a two-host fleet (see deploy/README.md): its router, the learner, one
# inference server and two workers; host B adds workers through its own router, which
# connects to this one (two_host_b.yaml). `navrl up` writes this run's id to runs/rl/run_id:
# host B must be started with it (--set transport.run_id=...), and with the same fleet key
# ($NAVRL_FLEET_KEY on both hosts, or A's runs/rl/fleet.key copied to B's runs/rl/).
# Every zenoh link is mutual TLS: this host's router listens on a tls/ endpoint that B's
# router connects to, and the local processes connect to it the same way, each presenting
# this host's certificate (make them first: deploy/zenoh/make_certs.sh deploy/certs hosta
# 10.0.0.1). Every message is also sealed under the fleet key. Stop: navrl down runs/rl.
fleet:
  roles: [router, infer, workers, learner]
  host: hosta  # programs and ids hosta-router, hosta-infer0, hosta-worker0, ...
  num_sim_workers: 2
  num_infer_servers: 1
  run_dir: runs/rl
  router: tls/10.0.0.1:7447
  router_connect: []  # B's router connects here
  sft_checkpoint: runs/rl/sft.safetensors
  tokenizer: runs/rl/rvq.safetensors
  pool: runs/rl/pool.json
transport:
  connect: ["tls/10.0.0.1:7447"]  # navrl status on this host
  tls_root_ca: deploy/certs/ca.pem
  tls_certificate: deploy/certs/hosta.pem
  tls_private_key: deploy/certs/hosta.key
  # the router forwards the fleet's keys only over links of these certificate names
  acl_common_names: [hosta, hostb]
