"""Signed weight updates: per-chunk signatures, chunking, reassembly and every way a bad one fails.

Each chunk carries its own Ed25519 signature by the learner's key pair (over every other
field and the sha256 of its data), checked with the learner's public key, so the
assembler verifies chunks one by one as they arrive and keeps only verified bytes; the
joined payload must then match the sha256 every chunk names.
"""

import dataclasses
import hashlib
import random

import msgpack
import pytest

from rl_service.net.messages import MessageError, WeightChunk, decode
from rl_service.net.signing import LearnerSigner
from rl_service.net.weights import (
    WeightAssembler,
    WeightVerificationError,
    sign_chunk,
    sign_weights,
    split_weights,
)

SIGNER = LearnerSigner.from_hex("11" * 32)  # the learner's key pair
KEY = SIGNER.verifier  # what a server holds: the public key only
PAYLOAD = bytes(range(256)) * 41 + b"tail"  # 10500 bytes


def _chunks(payload=PAYLOAD, version=3, key=SIGNER, chunk_bytes=1000):
    return split_weights(payload, version, key, chunk_bytes=chunk_bytes)


def _resigned(chunk, key=SIGNER, **changes):
    """``chunk`` with ``changes``, signed again: what a signer with a bug would send."""
    changed = dataclasses.replace(chunk, **changes)
    return dataclasses.replace(changed, signature=sign_chunk(changed, key))


def _add_all(asm, chunks):
    out = None
    for c in chunks:
        out = asm.add(c)
    return out


def test_chunk_signature_is_ed25519_over_the_documented_bytes():
    # The signed bytes are tag + msgpack([[[field, value] for every field but signature and
    # data, in field order: the run id and epoch of the weights too], sha256(data)]), signed
    # with the learner's Ed25519 private key; the public key alone verifies it.
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    chunk = _chunks(version=7)[4]
    header = [
        ["version", 7],
        ["chunk_index", 4],
        ["num_chunks", 11],
        ["total_bytes", len(PAYLOAD)],
        ["sha256", hashlib.sha256(PAYLOAD).hexdigest()],
        ["run_id", ""],
        ["epoch", 0],
    ]
    signed = b"navrl weight chunk v2\x00" + msgpack.packb(
        [header, hashlib.sha256(PAYLOAD[4000:5000]).digest()], use_bin_type=True
    )
    public = Ed25519PublicKey.from_public_bytes(bytes.fromhex(SIGNER.public_hex))
    public.verify(bytes.fromhex(chunk.signature), signed)  # raises when it does not match
    assert chunk.sha256 == sign_weights(PAYLOAD, 7, SIGNER)[0]
    assert len({c.signature for c in _chunks(version=7)}) == 11  # one signature per chunk


def test_split_and_assemble_out_of_order_over_the_wire():
    chunks = _chunks()
    assert len(chunks) == 11 and [c.chunk_index for c in chunks] == list(range(11))
    assert all(len(c.data) <= 1000 and c.total_bytes == len(PAYLOAD) for c in chunks)
    random.Random(0).shuffle(chunks)
    asm = WeightAssembler(KEY)
    out = [asm.add(decode(c.encode(), WeightChunk)) for c in chunks]
    assert out[:-1] == [None] * 10 and out[-1] == PAYLOAD
    assert asm.version == 3 and asm.held_bytes == 0
    assert all(asm.add(c) is None for c in chunks)  # a completed version again: ignored


def test_empty_payload_is_one_chunk():
    (chunk,) = _chunks(payload=b"")
    assert WeightAssembler(KEY).add(chunk) == b""


def test_a_tampered_chunk_is_rejected_on_arrival_and_never_kept():
    chunks = _chunks()
    asm = WeightAssembler(KEY)
    asm.add(chunks[0])
    bad = bytes([chunks[4].data[0] ^ 1]) + chunks[4].data[1:]
    with pytest.raises(WeightVerificationError) as info:
        asm.add(dataclasses.replace(chunks[4], data=bad))
    assert info.value.field == "signature" and "chunk 4 of 11" in str(info.value)
    assert asm.held_bytes == len(chunks[0].data)  # only the verified chunk is held
    assert _add_all(asm, chunks[1:]) == PAYLOAD  # the version still completes


@pytest.mark.parametrize(
    "change",
    [{"version": 4}, {"chunk_index": 5}, {"num_chunks": 12}, {"total_bytes": len(PAYLOAD) + 1}],
    ids=lambda c: next(iter(c)),
)
def test_the_mac_binds_every_header_field(change):
    with pytest.raises(WeightVerificationError) as info:
        WeightAssembler(KEY).add(dataclasses.replace(_chunks()[4], **change))
    assert info.value.field == "signature"


def test_another_key_pair_is_rejected():
    # an insider with the fleet key but not the learner's private key signs with its own
    with pytest.raises(WeightVerificationError, match="learner's key") as info:
        WeightAssembler(KEY).add(_chunks(key=LearnerSigner.generate())[0])
    assert info.value.field == "signature"
    with pytest.raises(WeightVerificationError):  # a server holding another public key
        WeightAssembler(LearnerSigner.generate().verifier).add(_chunks()[0])


def test_unsigned_weights_are_rejected():
    with pytest.raises(WeightVerificationError, match="signed") as info:
        WeightAssembler(KEY).add(dataclasses.replace(_chunks()[0], signature=""))
    assert info.value.field == "signature"


def test_signed_chunks_that_disagree_are_rejected():
    chunks = _chunks()
    asm = WeightAssembler(KEY)
    asm.add(chunks[0])
    with pytest.raises(WeightVerificationError) as info:
        asm.add(_resigned(chunks[1], total_bytes=len(PAYLOAD) + 1))
    assert info.value.field == "total_bytes" and asm.pending == []


def test_signed_chunks_whose_join_does_not_match_the_sha256_are_rejected():
    chunks = _chunks()
    chunks[4] = _resigned(chunks[4], data=bytes(len(chunks[4].data)))
    with pytest.raises(WeightVerificationError) as info:
        _add_all(WeightAssembler(KEY), chunks)
    assert info.value.field == "sha256"


def test_more_data_than_declared_is_rejected():
    chunks = _chunks(chunk_bytes=6000)  # 2 chunks
    asm = WeightAssembler(KEY)
    asm.add(_resigned(chunks[0], num_chunks=3))
    with pytest.raises(WeightVerificationError) as info:
        asm.add(_resigned(chunks[1], num_chunks=3, chunk_index=2, data=chunks[0].data))
    assert info.value.field == "data"


def test_two_signed_payloads_under_one_version_do_not_mix():
    a, b = _chunks(PAYLOAD), _chunks(PAYLOAD[::-1])
    asm = WeightAssembler(KEY)
    for x, y in zip(a[:-1], b[:-1], strict=True):
        assert asm.add(x) is None and asm.add(y) is None
    assert asm.add(b[-1]) == PAYLOAD[::-1]  # the first complete one is applied
    assert asm.add(a[-1]) is None and asm.pending == []  # the other is of a done version


def test_stale_and_interleaved_versions():
    v1, v2, v3 = (_chunks(PAYLOAD + bytes([v]), v) for v in (1, 2, 3))
    asm = WeightAssembler(KEY)
    for a, b in zip(v1[:-1], v2[:-1], strict=True):  # interleaved
        assert asm.add(a) is None and asm.add(b) is None
    assert asm.add(v2[-1]) == PAYLOAD + bytes([2])  # the newer complete version wins
    assert asm.pending == []  # and the older unfinished one is dropped
    assert asm.add(v1[-1]) is None  # older than the completed version: ignored
    assert asm.version == 2
    assert _add_all(asm, v3) == PAYLOAD + bytes([3])


def test_bounds_on_chunk_size_and_chunks_in_flight():
    asm = WeightAssembler(KEY, max_chunk_bytes=1000, max_chunks=11)
    with pytest.raises(MessageError) as info:
        asm.add(_chunks(chunk_bytes=1001)[0])
    assert info.value.field == "data" and "at most 1000 bytes, got 1001" in str(info.value)
    with pytest.raises(MessageError) as info:
        asm.add(_chunks(PAYLOAD + bytes(600))[0])  # 12 chunks
    assert info.value.field == "num_chunks" and "at most 11 chunks" in str(info.value)
    with pytest.raises(MessageError) as info:  # more bytes than its chunks can hold
        asm.add(_resigned(_chunks()[0], num_chunks=2))
    assert info.value.field == "total_bytes"
    assert asm.pending == [] and _add_all(asm, _chunks()) == PAYLOAD


def test_a_stalled_far_future_version_cannot_block_a_legit_one():
    # A replayed, signed partial of a far-future version fills every slot and never
    # completes; the legit version's chunks keep arriving, so the stalled one goes.
    asm = WeightAssembler(KEY, max_chunks=11, max_pending=2)
    far1, far2 = _chunks(version=10**9), _chunks(PAYLOAD[:-1], version=10**9 + 1)
    asm.add(far1[0])
    assert asm.add(far2[0]) is None and len(asm.pending) == 1  # 11 + 11 > 11 chunks: evicts
    legit = _chunks(PAYLOAD[:-2], version=4)
    assert _add_all(asm, legit) == PAYLOAD[:-2]
    assert asm.version == 4 and asm.evicted == 2
    # with room for several, a version that keeps gaining chunks is never the one evicted
    asm = WeightAssembler(KEY, max_chunks=33, max_pending=2)
    v5, v6 = _chunks(version=5), _chunks(PAYLOAD[:-1], version=6)
    asm.add(far1[0])
    for a, b in zip(v5[:-1], v6[:-1], strict=True):
        asm.add(a)
        asm.add(b)
    assert [v for v, *_ in asm.pending] == [5, 6]  # the stalled far-future one went
    assert asm.add(v6[-1]) == PAYLOAD[:-1]


def test_empty_keys_and_bounds_are_refused():
    with pytest.raises(ValueError, match="max_chunks"):
        WeightAssembler(KEY, max_chunks=0)
    with pytest.raises(ValueError):
        sign_weights(b"x", -1, SIGNER)
    with pytest.raises(ValueError):
        split_weights(b"x", 1, SIGNER, chunk_bytes=0)
