"""Signed, chunked transfer of policy weights: signing, splitting and reassembly.

The learner signs a weights payload and splits it into
:class:`~rl_service.net.messages.WeightChunk` messages, each with its own Ed25519 signature
made with the learner's private key (:mod:`rl_service.net.signing`), so an inference server
verifies every chunk on its own as it arrives, with the learner's public key, and buffers
only verified bytes; the joined payload must then match the sha256 every chunk carries. The
fleet key (which every process holds) cannot sign weights. The chunk message itself (its
fields and their checks) is defined with the other messages in
:mod:`rl_service.net.messages`.

Offers:
    WeightVerificationError: the error that weights failing verification raise (a
        :class:`~rl_service.net.specs.MessageError`).
    sign_weights: (sha256, signature) of a whole payload under a version.
    sign_chunk / verify_chunk: the signature of one chunk over all its other fields and its
        data's digest, and its check.
    split_weights: a payload into signed chunks.
    WeightAssembler: verifies chunks one by one and joins them into payloads, within bounds.
"""

import dataclasses
import hashlib
import hmac
import math

import msgpack

from rl_service.net.messages import WeightChunk
from rl_service.net.signing import LearnerSigner, LearnerVerifier, SignatureError
from rl_service.net.specs import INT64_MAX, MessageError, field_specs

__all__ = [
    "WeightAssembler",
    "WeightVerificationError",
    "sign_chunk",
    "sign_weights",
    "split_weights",
    "verify_chunk",
]


class WeightVerificationError(MessageError):
    """Weights whose sha256 or signature does not match, or whose chunks disagree."""


_CHUNK_TAG = b"navrl weight chunk v2\x00"  # domain separation of the chunk signature
_PAYLOAD_TAG = b"navrl weights v2\x00"  # of a whole payload's


def sign_weights(payload: bytes, version: int, signer: LearnerSigner) -> tuple[str, str]:
    """Returns (sha256 hex of payload, the learner's signature of version + digest).

    The signature covers ``version.to_bytes(8, "big") + sha256(payload).digest()``, so a
    payload cannot be replayed under another version. Chunks carry their own signature
    instead (see :func:`sign_chunk`); this one signs a whole payload kept in one piece.
    """
    if not 0 <= version <= INT64_MAX:
        raise ValueError(f"expected version in [0, 2**63), got {version}")
    digest = hashlib.sha256(payload).digest()
    return digest.hex(), signer.sign(_PAYLOAD_TAG, version.to_bytes(8, "big") + digest)


def _chunk_bytes(chunk: WeightChunk) -> bytes:
    header = [
        [n, getattr(chunk, n)] for n in field_specs(WeightChunk) if n not in ("signature", "data")
    ]
    return msgpack.packb([header, hashlib.sha256(chunk.data).digest()], use_bin_type=True)


def sign_chunk(chunk: WeightChunk, signer: LearnerSigner) -> str:
    """Returns the learner's signature (hex) of one chunk; its ``signature`` is not read.

    The signature covers every other field of :class:`WeightChunk` (version, chunk index,
    chunk count, total size, the whole payload's sha256, run id, epoch and any field added
    later) and the sha256 of the chunk's ``data``, so each chunk is verified on its own as it
    arrives and cannot be moved to another version, position, payload, run or epoch.
    """
    return signer.sign(_CHUNK_TAG, _chunk_bytes(chunk))


def verify_chunk(chunk: WeightChunk, verifier: LearnerVerifier) -> None:
    """Checks a chunk's signature against the learner's public key.

    Raises:
        WeightVerificationError: Unsigned, or not signed by the learner (field ``signature``).
    """
    what = f"weights chunk {chunk.chunk_index} of {chunk.num_chunks} of version {chunk.version}"
    try:
        verifier.verify(_CHUNK_TAG, _chunk_bytes(chunk), chunk.signature, what)
    except SignatureError as exc:
        raise WeightVerificationError("signature", exc.detail) from None


def split_weights(
    payload: bytes,
    version: int,
    signer: LearnerSigner,
    chunk_bytes: int = 4 * 2**20,
    run_id: str = "",
    epoch: int = 0,
) -> list[WeightChunk]:
    """Splits ``payload`` into chunks of at most ``chunk_bytes`` bytes, each signed.

    Every chunk carries the payload's sha256, the (``run_id``, ``epoch``) the version
    belongs to, and its own signature by ``signer`` (:func:`sign_chunk`).
    """
    if chunk_bytes < 1:
        raise ValueError(f"expected chunk_bytes >= 1, got {chunk_bytes}")
    sha = hashlib.sha256(payload).hexdigest()
    n = max(1, math.ceil(len(payload) / chunk_bytes))
    view = memoryview(payload)
    chunks = []
    for i in range(n):
        unsigned = WeightChunk(
            version,
            i,
            n,
            len(payload),
            sha,
            "",
            view[i * chunk_bytes : (i + 1) * chunk_bytes],
            run_id,
            epoch,
        )
        chunks.append(dataclasses.replace(unsigned, signature=sign_chunk(unsigned, signer)))
    return chunks


@dataclasses.dataclass
class _Partial:
    """The verified chunks of one version (one payload) received so far."""

    head: WeightChunk  # the first chunk received; later ones must agree with it
    chunks: dict[int, bytes]
    received: int = 0  # bytes held in chunks
    last: int = 0  # the assembler's tick when this version last gained a chunk


class WeightAssembler:
    """Verifies weight chunks one by one as they arrive and joins them into payloads.

    Feed every received chunk to :meth:`add`. A chunk is checked against its own signature (and
    the size bound) before anything is kept, so only verified bytes are ever buffered; it
    returns the payload when the last chunk of a version arrives and the joined bytes match
    the payload's sha256. Chunks of a version not newer than the last completed one are
    ignored; completing a version drops the unfinished older ones.

    Bounds: at most ``max_pending`` unfinished versions and ``max_chunks`` chunks declared
    by them (so a version once started can always finish); a version needing more is
    refused. A new version that does not fit evicts the unfinished version that gained a
    chunk least recently, whatever its number: a stalled version (a replayed partial, a
    far-future version that never completes) cannot block a version whose chunks keep
    arriving. Unfinished versions are told apart by (version, sha256), so two signed
    payloads under one number do not corrupt each other. Not thread-safe: feed it from one
    thread, or under a lock.

    Args:
        verifier: The learner's public key.
        max_chunk_bytes: Most ``data`` bytes of one chunk.
        max_chunks: Most chunks held for unfinished versions (declared ``num_chunks``).
        max_pending: Most unfinished versions assembled at once.
    """

    def __init__(
        self,
        verifier: LearnerVerifier,
        max_chunk_bytes: int = 8 * 2**20,
        max_chunks: int = 512,
        max_pending: int = 2,
    ) -> None:
        """Creates an assembler verifying with the learner's public key."""
        for name, value in (
            ("max_chunk_bytes", max_chunk_bytes),
            ("max_chunks", max_chunks),
            ("max_pending", max_pending),
        ):
            if value < 1:
                raise ValueError(f"{name}: expected >= 1, got {value}")
        self._verifier = verifier
        self.max_chunk_bytes, self.max_chunks, self.max_pending = (
            max_chunk_bytes,
            max_chunks,
            max_pending,
        )
        self._pending: dict[tuple[int, str], _Partial] = {}
        self._tick = 0
        self.version: int | None = None  # the last completed version
        self.evicted = 0  # unfinished versions dropped to make room for another

    @property
    def held_bytes(self) -> int:
        """Verified bytes held for unfinished versions."""
        return sum(p.received for p in self._pending.values())

    @property
    def pending(self) -> list[tuple[int, int, int]]:
        """(version, chunks received, chunks declared) of each unfinished version."""
        return [(v, len(p.chunks), p.head.num_chunks) for (v, _), p in self._pending.items()]

    def add(self, chunk: WeightChunk) -> bytes | None:
        """Verifies and adds a chunk; returns the payload when its version is complete.

        Raises:
            MessageError: The chunk exceeds a bound: ``data`` over ``max_chunk_bytes``,
                ``num_chunks`` over ``max_chunks``, or ``total_bytes`` more than its chunks
                can hold. Nothing of it is kept.
            WeightVerificationError: The chunk is unsigned or not signed by the learner (it is
                dropped, nothing else changes); or signed chunks of one payload disagree or
                join to bytes that do not match its sha256 (that version is dropped).
        """
        if len(chunk.data) > self.max_chunk_bytes:
            raise MessageError(
                "data", f"expected at most {self.max_chunk_bytes} bytes, got {len(chunk.data)}"
            )
        verify_chunk(chunk, self._verifier)
        v = chunk.version
        if self.version is not None and v <= self.version:
            return None
        part = self._pending.get((v, chunk.sha256)) or self._start(chunk)
        for name in ("num_chunks", "total_bytes"):
            want, got = getattr(part.head, name), getattr(chunk, name)
            if want != got:
                del self._pending[(v, chunk.sha256)]
                raise WeightVerificationError(
                    name, f"expected {want!r} as in the other chunks of version {v}, got {got!r}"
                )
        if chunk.chunk_index in part.chunks:
            return None
        part.received += len(chunk.data)
        if part.received > part.head.total_bytes:
            del self._pending[(v, chunk.sha256)]
            raise WeightVerificationError(
                "data", f"expected {part.head.total_bytes} bytes in all, got {part.received}"
            )
        part.chunks[chunk.chunk_index] = chunk.data
        self._tick += 1
        part.last = self._tick
        if len(part.chunks) < part.head.num_chunks:
            return None
        del self._pending[(v, chunk.sha256)]
        payload = b"".join(part.chunks[i] for i in range(part.head.num_chunks))
        if len(payload) != part.head.total_bytes:
            raise WeightVerificationError(
                "total_bytes", f"expected {part.head.total_bytes} bytes, got {len(payload)}"
            )
        sha = hashlib.sha256(payload).hexdigest()
        if not hmac.compare_digest(sha, part.head.sha256):
            raise WeightVerificationError("sha256", f"expected {part.head.sha256}, got {sha}")
        self.version = v
        self._pending = {k: p for k, p in self._pending.items() if k[0] > v}
        return payload

    def _start(self, chunk: WeightChunk) -> _Partial:
        """Makes room for a new version (evicting the least recently progressed) and starts it."""
        n = chunk.num_chunks
        if n > self.max_chunks:
            raise MessageError(
                "num_chunks", f"expected at most {self.max_chunks} chunks in flight, got {n}"
            )
        if chunk.total_bytes > n * self.max_chunk_bytes:
            raise MessageError(
                "total_bytes",
                f"expected at most {n} x {self.max_chunk_bytes} bytes in {n} chunks, "
                f"got {chunk.total_bytes}",
            )

        def fits() -> bool:
            declared = sum(p.head.num_chunks for p in self._pending.values())
            return len(self._pending) < self.max_pending and declared + n <= self.max_chunks

        while not fits():
            del self._pending[min(self._pending, key=lambda k: self._pending[k].last)]
            self.evicted += 1
        part = self._pending[(chunk.version, chunk.sha256)] = _Partial(chunk, {})
        return part
