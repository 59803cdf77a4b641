"""The network layer (torch-free).

The network layer: wire codec, messages, weight signing and reassembly, envelope, keys,
transport, membership and the router session. Torch-free.

Every process meets the others only through the messages of :mod:`rl_service.net.messages`
on the keys of :mod:`rl_service.net.keys`, sealed by :mod:`rl_service.net.envelope`.
"""
