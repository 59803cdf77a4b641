"""Zenoh sessions for navrl processes, and the sealed messages they exchange.

On one machine every process connects to the ``navrl router`` endpoint (or peers on explicit
``tcp/127.0.0.1:<port>`` endpoints), multicast and gossip scouting off. Between machines one
router per host, routers connected to each other over ``tls/`` links with mutual TLS
(``transport.tls_*``; ``deploy/zenoh/``, ``deploy/README.md``). Data that must arrive is
published with congestion control BLOCK.

Every message on the fleet's keys travels in the envelope of :mod:`rl_service.net.envelope`
(``auth``: the process's :class:`~rl_service.net.envelope.FleetAuth`, or None with
``transport.authenticate`` off): :func:`put_message` seals, :func:`subscribe` opens each
sample in the zenoh callback and hands on only what opened (the refused are counted on
``auth.stats``, so nothing unverified is ever queued), :func:`query_message` seals a request
and takes the first reply that opens bound to it, :func:`reply_message` seals a reply.

Zenoh's own access control narrows a multi-host router further: with ``acl_common_names``
(:func:`access_control_settings`) it forwards the fleet's keys only for links whose TLS
certificate names one of the fleet's hosts, and nothing else for anyone (default deny).

Offers:
    zenoh_config, open_session, access_control_settings, ACL_MESSAGES, put_message,
    subscribe, query_message, reply_message, open_payload, free_port.
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Callable, Sequence

import zenoh

from rl_service.config import TransportConfig
from rl_service.net.envelope import AuthError, FleetAuth, Opened
from rl_service.net.messages import InferenceReply, Message, MessageError, decode, encode

__all__ = [
    "ACL_MESSAGES",
    "access_control_settings",
    "free_port",
    "open_payload",
    "open_session",
    "put_message",
    "query_message",
    "reply_message",
    "subscribe",
    "zenoh_config",
]


def zenoh_config(
    t: TransportConfig,
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    connect_timeout_s: float = 60.0,
    acl_common_names: Sequence[str] = (),
) -> zenoh.Config:
    """A zenoh config: mode, explicit endpoints, scouting off unless asked for, TLS files.

    A client keeps trying its endpoints for ``connect_timeout_s`` before giving up, so a
    fleet's processes may start before their router listens. With ``t.tls_root_ca`` set,
    ``tls/`` links verify their peer against that CA; with ``t.tls_certificate`` the process
    presents that certificate when it listens and when it connects; ``t.tls_mutual`` makes a
    listener refuse a peer without a certificate of the CA. With ``acl_common_names`` (a
    router of a multi-host fleet, mutual TLS) zenoh's access control is on:
    :func:`access_control_settings` of ``t.namespace``.
    """
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode or t.mode))
    c.insert_json5("connect/endpoints", json.dumps(list(t.connect if connect is None else connect)))
    c.insert_json5("listen/endpoints", json.dumps(list(t.listen if listen is None else listen)))
    if (mode or t.mode) == "client":  # wait for a router that is still starting up
        c.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_s * 1000)))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(t.multicast_scouting)))
    c.insert_json5("scouting/gossip/enabled", json.dumps(bool(t.multicast_scouting)))
    tls = tls_settings(t)
    if tls:
        c.insert_json5("transport/link/tls", json.dumps(tls))
    if acl_common_names:
        acl = access_control_settings(t.namespace, acl_common_names)
        c.insert_json5("access_control", json.dumps(acl))
    return c


# Every message kind zenoh's access control filters (zenoh 1.x ``AclMessage``).
ACL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)


def access_control_settings(namespace: str, common_names: Sequence[str]) -> dict:
    """Zenoh's ``access_control`` section: the fleet's keys for the fleet's hosts only.

    Default deny. One rule allows every message kind (:data:`ACL_MESSAGES`), both flows, on
    ``<namespace>/**``, to one subject: the links whose peer presented a TLS certificate
    with one of ``common_names`` (each host's CN, ``make_certs.sh``; the other hosts' routers
    and this host's own processes). Anything else (another CN, even under the fleet's CA;
    a plain tcp link; a key outside the namespace) is dropped by the router. Only links
    with a client certificate have a CN, so the router must listen with mutual TLS.

    Raises:
        ValueError: No common name, or one that is empty or not a str.
    """
    names = list(common_names)
    bad = [n for n in names if not isinstance(n, str) or not n.strip()]
    if not names or bad:
        raise ValueError(f"acl common names: expected non-empty host CNs, got {names!r}")
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "fleet_keys",
                "permission": "allow",
                "flows": ["ingress", "egress"],
                "messages": list(ACL_MESSAGES),
                "key_exprs": [f"{namespace}/**"],
            }
        ],
        "subjects": [{"id": "fleet_hosts", "cert_common_names": names}],
        "policies": [{"id": "fleet", "rules": ["fleet_keys"], "subjects": ["fleet_hosts"]}],
    }


def tls_settings(t: TransportConfig) -> dict:
    """The ``transport.link.tls`` section of zenoh's config for ``t`` ({} without TLS)."""
    tls: dict = {}
    if t.tls_root_ca:
        tls["root_ca_certificate"] = t.tls_root_ca
    if t.tls_certificate:
        for side in ("listen", "connect"):
            tls[f"{side}_certificate"] = t.tls_certificate
            tls[f"{side}_private_key"] = t.tls_private_key
    if tls:
        tls["enable_mtls"] = bool(t.tls_mutual)
    return tls


def open_session(t: TransportConfig, **kwargs) -> zenoh.Session:
    """Open a session (use it with ``with``)."""
    return zenoh.open(zenoh_config(t, **kwargs))


def _seal(auth: FleetAuth | None, key: str, body: bytes, bound_to: bytes = b"") -> bytes:
    return body if auth is None else auth.seal(key, body, bound_to)


def open_payload(
    auth: FleetAuth | None,
    key: str,
    data: bytes,
    received: float | None = None,
    bound_to: bytes = b"",
) -> Opened:
    """Opens what arrived on ``key`` (with ``auth`` None: the bytes as they are).

    Raises:
        AuthError: The envelope is refused (counted on ``auth.stats``).
    """
    if auth is None:
        return Opened(key, "", 0, 0, time.time() if received is None else received, b"", data)
    return auth.open(key, data, received, bound_to)


def put_message(session: zenoh.Session, key: str, msg: Message, auth: FleetAuth | None) -> None:
    """Seal and publish a message reliably (congestion control BLOCK)."""
    session.put(
        key, _seal(auth, key, encode(msg)), congestion_control=zenoh.CongestionControl.BLOCK
    )


def subscribe(
    session: zenoh.Session,
    key: str,
    auth: FleetAuth | None,
    handler: Callable[[Opened], None],
):
    """Subscribe to ``key``; ``handler`` gets every sample that opens, nothing else.

    The envelope is checked in the zenoh callback (before anything is queued); a refused
    sample is dropped and counted on ``auth.stats``. ``handler`` should only enqueue.
    """

    def on_sample(sample) -> None:
        try:
            opened = open_payload(auth, str(sample.key_expr), bytes(sample.payload.to_bytes()))
        except AuthError:
            return
        handler(opened)

    return session.declare_subscriber(key, on_sample)


def query_message(
    session: zenoh.Session,
    key: str,
    msg: Message,
    auth: FleetAuth | None,
    timeout_s: float = 30.0,
) -> InferenceReply:
    """Send a sealed query; returns the first reply that opens bound to it and decodes.

    The query goes to every queryable on ``key`` and replies are taken as they come, so an
    impostor's queryable can neither hide the genuine reply nor stand in for it: a reply
    that does not open (bound to this request's MAC), does not decode, or names another
    request id is skipped.

    Raises:
        TimeoutError: No acceptable reply within the timeout.
        MessageError: Replies came, none acceptable (the last reason).
    """
    sealed = _seal(auth, key, encode(msg))
    bound = FleetAuth.mac_of(sealed) if auth is not None else b""
    replies = session.get(
        key,
        payload=sealed,
        timeout=timeout_s,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    problem: MessageError | None = None
    for reply in replies:
        if reply.ok is None:
            problem = MessageError("reply", "expected a sealed reply, got a zenoh error reply")
            continue
        try:
            opened = open_payload(
                auth, str(reply.ok.key_expr), bytes(reply.ok.payload.to_bytes()), bound_to=bound
            )
            out = decode(opened.body, InferenceReply)
        except MessageError as exc:  # AuthError included
            problem = exc
            continue
        if out.request_id != getattr(msg, "request_id", out.request_id):
            problem = MessageError(
                "request_id", f"expected {msg.request_id!r}, got {out.request_id!r}"
            )
            continue
        return out
    if problem is not None:
        raise problem
    raise TimeoutError(f"no reply on {key} within {timeout_s} s")


def reply_message(query, request: Opened, body: bytes, auth: FleetAuth | None) -> None:
    """Seal ``body`` (an encoded reply) bound to ``request`` and send it as the query's reply."""
    key = str(query.key_expr)
    query.reply(query.key_expr, _seal(auth, key, body, request.mac))


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (for tests and local fleets)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
