"""Zenoh sessions for navrl processes, from the config's transport section.

On one machine every process connects to the ``navrl router`` endpoint (or peers on explicit
``tcp/127.0.0.1:<port>`` endpoints), multicast and gossip scouting off. Between machines one
router per host, routers connected to each other (``deploy/zenoh/``). Data that must arrive
is published with congestion control BLOCK; zenoh callbacks only enqueue work.

Offers:
    zenoh_config, open_session, put_message, query_message, free_port.
"""

from __future__ import annotations

import json
import socket
from collections.abc import Sequence

import zenoh

from rl_service.config import TransportConfig
from rl_service.messages import InferenceReply, MessageError, decode, encode

__all__ = ["free_port", "open_session", "put_message", "query_message", "zenoh_config"]


def zenoh_config(
    t: TransportConfig,
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    connect_timeout_s: float = 60.0,
) -> zenoh.Config:
    """A zenoh config: mode, explicit endpoints, scouting off unless asked for.

    A client keeps trying its endpoints for ``connect_timeout_s`` before giving up, so a
    fleet's processes may start before their router listens.
    """
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode or t.mode))
    c.insert_json5("connect/endpoints", json.dumps(list(t.connect if connect is None else connect)))
    c.insert_json5("listen/endpoints", json.dumps(list(t.listen if listen is None else listen)))
    if (mode or t.mode) == "client":  # wait for a router that is still starting up
        c.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_s * 1000)))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(t.multicast_scouting)))
    c.insert_json5("scouting/gossip/enabled", json.dumps(bool(t.multicast_scouting)))
    return c


def open_session(t: TransportConfig, **kwargs) -> zenoh.Session:
    """Open a session (use it with ``with``)."""
    return zenoh.open(zenoh_config(t, **kwargs))


def put_message(session: zenoh.Session, key: str, msg) -> None:
    """Publish a message reliably (congestion control BLOCK)."""
    session.put(key, encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)


def query_message(session: zenoh.Session, key: str, msg, timeout_s: float = 30.0) -> InferenceReply:
    """Send a query and decode the first reply as an :class:`InferenceReply`.

    Raises:
        TimeoutError: No reply within the timeout.
        MessageError: The reply does not decode.
    """
    replies = session.get(
        key, payload=encode(msg), timeout=timeout_s, target=zenoh.QueryTarget.BEST_MATCHING
    )
    for reply in replies:
        if reply.ok is not None:
            return decode(bytes(reply.ok.payload.to_bytes()), InferenceReply)
        raise MessageError("reply", f"error reply: {bytes(reply.err.payload.to_bytes())!r}")
    raise TimeoutError(f"no reply on {key} within {timeout_s} s")


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (for tests and local fleets)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
