"""The network layer: how navrl processes talk over zenoh. Torch-free.

Every process meets the others only through the messages of :mod:`rl_service.net.messages`
on the keys of :mod:`rl_service.net.keys`, sealed by :mod:`rl_service.net.envelope`. The
modules, from the bytes up:

- :mod:`~rl_service.net.specs`: field specs (what a message field may hold), MessageError;
- :mod:`~rl_service.net.wire`: the Message base class and the msgpack codec;
- :mod:`~rl_service.net.messages`: every message schema (jobs, results, requests, replies,
  weight chunks, announcements, status), re-exporting specs and wire;
- :mod:`~rl_service.net.weights`: signing, splitting and verified reassembly of weights;
- :mod:`~rl_service.net.envelope`: the fleet-key envelope (MAC, run id, replay guard);
- :mod:`~rl_service.net.keys`: every zenoh key expression, and the role names;
- :mod:`~rl_service.net.transport`: sessions (TLS, access control), put, subscribe, query;
- :mod:`~rl_service.net.membership`: signed announcements and who is a member;
- :mod:`~rl_service.net.router`: the router process (``navrl router``), with a typed main.
"""
