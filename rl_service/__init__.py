"""navrl shared core: config, wire messages, zenoh keys, the token interface and the RVQ tokenizer.

Every process role (simulator worker, inference server, learner) imports this package and
nothing of the others; processes meet only through the messages of
:mod:`rl_service.net.messages` on the keys of :mod:`rl_service.net.keys`.
"""

__version__ = "0.1.0"
