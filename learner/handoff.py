"""What learner ranks hand each other, sealed: rollouts as messages, MACs under the launch secret.

Torch-free, so the hand-off format is tested on its own. :func:`pack_results` turns one
iteration's rollouts (and the trainer's RNG state) into bytes without pickle;
:func:`seal_handoff` / :func:`open_handoff` add and check an HMAC-SHA256 under the secret
rank 0 drew for this launch, over the hand-off's sequence number and bytes;
:func:`join_proof` is what a rank writes to the rendezvous store to show it holds the secret.
The collectives that carry them are :mod:`learner.distributed`.

Offers:
    pack_results, unpack_results, seal_handoff, open_handoff, join_proof, MAC_LEN,
    PAYLOAD_SCHEMA.
"""

from __future__ import annotations

import hashlib
import hmac
import json
from collections.abc import Sequence

import msgpack

from rl_service.net.messages import MessageError, RolloutResult, decode, encode

__all__ = [
    "MAC_LEN",
    "PAYLOAD_SCHEMA",
    "join_proof",
    "open_handoff",
    "pack_results",
    "seal_handoff",
    "unpack_results",
]

PAYLOAD_SCHEMA = 1  # of pack_results
MAC_LEN = 32
_HANDOFF_TAG = b"navrl rank hand-off v1\x00"
_JOIN_TAG = b"navrl rank join v1\x00"


def pack_results(results: Sequence[RolloutResult], rng_state: dict | None = None) -> bytes:
    """One iteration's rollouts (and the trainer's RNG state) as bytes, without pickle.

    Each result is its fleet message (:func:`rl_service.net.messages.encode`); the RNG state is
    JSON (numpy's bit-generator state holds 128-bit integers, which msgpack cannot).
    """
    return msgpack.packb(
        {
            "schema": PAYLOAD_SCHEMA,
            "rng": json.dumps(rng_state),
            "results": [encode(r) for r in results],
        },
        use_bin_type=True,
    )


def unpack_results(data: bytes) -> tuple[list[RolloutResult], dict | None]:
    """:func:`pack_results` undone: ``(results, rng_state)``.

    Raises:
        MessageError: Not a payload of this schema (each result is checked as a message).
    """
    try:
        obj = msgpack.unpackb(data, raw=False)
    except (ValueError, msgpack.UnpackException) as exc:
        raise MessageError(
            "payload", f"expected msgpack, got bytes it cannot read ({exc})"
        ) from exc
    if not isinstance(obj, dict) or obj.get("schema") != PAYLOAD_SCHEMA:
        got = obj.get("schema") if isinstance(obj, dict) else type(obj).__name__
        raise MessageError("schema", f"expected {PAYLOAD_SCHEMA}, got {got!r}", "rank payload")
    return [decode(b, RolloutResult) for b in obj["results"]], json.loads(obj["rng"])


def join_proof(secret: bytes, rank: int) -> bytes:
    """What rank ``rank`` writes to the rendezvous store when it joins: proof of the secret."""
    return hmac.new(secret, _JOIN_TAG + str(rank).encode(), hashlib.sha256).hexdigest().encode()


def seal_handoff(secret: bytes, seq: int, data: bytes) -> bytes:
    """``data`` with its MAC under the launch's ``secret`` (the ``seq``-th hand-off)."""
    mac = hmac.new(secret, _HANDOFF_TAG + seq.to_bytes(8, "big") + data, hashlib.sha256)
    return data + mac.digest()


def open_handoff(secret: bytes, seq: int, sealed: bytes) -> bytes:
    """The bytes of a :func:`seal_handoff` hand-off.

    Raises:
        MessageError: It is shorter than a MAC, or its MAC is not the secret's over this
            sequence number and these bytes (a process without the secret, or a replay).
    """
    if len(sealed) < MAC_LEN:
        raise MessageError("handoff", f"expected >= {MAC_LEN} bytes, got {len(sealed)}")
    data, mac = sealed[:-MAC_LEN], sealed[-MAC_LEN:]
    want = hmac.new(secret, _HANDOFF_TAG + seq.to_bytes(8, "big") + data, hashlib.sha256)
    if not hmac.compare_digest(mac, want.digest()):
        raise MessageError(
            "handoff",
            f"expected hand-off {seq} sealed under this launch's secret, got another MAC (a "
            "process that is not rank 0, or a replay)",
            "rank payload",
        )
    return data
