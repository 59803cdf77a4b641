# navrl router --listen tls/10.0.0.2:7447 --connect tls/10.0.0.1:7447 --config deploy/configs/two_host_b.yaml
#
# Host B (10.0.0.2) of a two-host fleet (see deploy/README.md): a router joined to host A's
# over mutual TLS, and simulator workers connected to it:
#   navrl sim-worker --id hostb-w0 --tokenizer runs/rl/rvq.safetensors \
#       --config deploy/configs/two_host_b.yaml
# Every setting but the transport must be host A's (here: the defaults, as in
# two_host_a.yaml). Certificates: deploy/zenoh/make_certs.sh deploy/certs hostb 10.0.0.2, with
# the CA of host A's (copy ca.pem, never ca.key).
transport:
  connect: ["tls/10.0.0.2:7447"]
  tls_root_ca: deploy/certs/ca.pem
  tls_certificate: deploy/certs/hostb.pem
  tls_private_key: deploy/certs/hostb.key
