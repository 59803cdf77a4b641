# navrl up deploy/configs/two_host_b.yaml --set transport.run_id=$(ssh 10.0.0.1 cat runs/rl/run_id) --set transport.learner_public_key=$(ssh 10.0.0.1 cat runs/rl/learner.pub)
#
# Host B (10.0.0.2) of a two-host fleet (see deploy/README.md): a router that connects to host
# A's over mutual TLS, and four simulator workers connected to it, supervised like host A's
# (navrl down runs/rl stops them; logs in runs/rl/logs/<run id>/). Start host A first: this
# host takes A's run id and learner public key (set below, or --set) and A's fleet key
# ($NAVRL_FLEET_KEY, or A's runs/rl/fleet.key copied to runs/rl/fleet.key here). The one input
# file, the tokenizer, is A's runs/rl/rvq.safetensors copied to the same path here. Every
# setting but fleet and transport must be host A's (here: the defaults, as in
# two_host_a.yaml). Certificates: deploy/zenoh/make_certs.sh deploy/certs hostb 10.0.0.2, with
# the CA of host A's (copy ca.pem, never ca.key).
fleet:
  roles: [router, workers]
  host: hostb  # programs and ids hostb-router, hostb-worker0, ...: unique across the hosts
  num_sim_workers: 4
  run_dir: runs/rl
  router: tls/10.0.0.2:7447
  router_connect: ["tls/10.0.0.1:7447"]  # host A's router
  tokenizer: runs/rl/rvq.safetensors  # copied from host A
transport:
  run_id: ""  # host A's runs/rl/run_id (or --set transport.run_id=...)
  learner_public_key: ""  # host A's runs/rl/learner.pub (or --set transport.learner_public_key=...)
  connect: ["tls/10.0.0.2:7447"]  # navrl status on this host
  tls_root_ca: deploy/certs/ca.pem
  tls_certificate: deploy/certs/hostb.pem
  tls_private_key: deploy/certs/hostb.key
  # the router forwards the fleet's keys only over links of these certificate names
  acl_common_names: [hosta, hostb]
