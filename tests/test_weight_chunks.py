"""Signed weight updates: HMAC signing, chunking, reassembly and every way a bad update fails."""

import dataclasses
import hashlib
import hmac
import random

import pytest

from rl_service.messages import (
    MessageError,
    WeightAssembler,
    WeightChunk,
    WeightVerificationError,
    decode,
    sign_weights,
    split_weights,
)

KEY = b"shared secret"
PAYLOAD = bytes(range(256)) * 41 + b"tail"  # 10500 bytes


def _chunks(payload=PAYLOAD, version=3, key=KEY, chunk_bytes=1000):
    return split_weights(payload, version, key, chunk_bytes=chunk_bytes)


def test_sign_weights_matches_hmac_computed_directly():
    sha, mac = sign_weights(PAYLOAD, 7, KEY)
    digest = hashlib.sha256(PAYLOAD).digest()
    assert sha == digest.hex()
    assert mac == hmac.new(KEY, (7).to_bytes(8, "big") + digest, hashlib.sha256).hexdigest()
    assert sign_weights(PAYLOAD, 8, KEY)[1] != mac
    chunks = _chunks(version=7)
    assert {(c.sha256, c.hmac) for c in chunks} == {(sha, mac)}


def test_split_and_assemble_out_of_order_over_the_wire():
    chunks = _chunks()
    assert len(chunks) == 11 and [c.chunk_index for c in chunks] == list(range(11))
    assert all(len(c.data) <= 1000 and c.total_bytes == len(PAYLOAD) for c in chunks)
    random.Random(0).shuffle(chunks)
    asm = WeightAssembler(KEY)
    out = [asm.add(decode(c.encode(), WeightChunk)) for c in chunks]
    assert out[:-1] == [None] * 10 and out[-1] == PAYLOAD
    assert asm.version == 3
    assert all(asm.add(c) is None for c in chunks)  # a completed version again: ignored


def test_empty_payload_is_one_chunk():
    (chunk,) = _chunks(payload=b"")
    assert WeightAssembler(KEY).add(chunk) == b""


def _add_all(asm, chunks):
    out = None
    for c in chunks:
        out = asm.add(c)
    return out


def test_tampered_chunk_is_rejected():
    chunks = _chunks()
    bad = bytes([chunks[4].data[0] ^ 1]) + chunks[4].data[1:]
    chunks[4] = dataclasses.replace(chunks[4], data=bad)
    with pytest.raises(WeightVerificationError) as info:
        _add_all(WeightAssembler(KEY), chunks)
    assert info.value.field == "sha256"


def test_wrong_key_is_rejected():
    with pytest.raises(WeightVerificationError) as info:
        _add_all(WeightAssembler(b"another key"), _chunks())
    assert info.value.field == "hmac"


def test_unsigned_weights_are_rejected():
    chunks = [dataclasses.replace(c, hmac="") for c in _chunks()]
    with pytest.raises(WeightVerificationError, match="signed") as info:
        _add_all(WeightAssembler(KEY), chunks)
    assert info.value.field == "hmac"


def test_signature_is_bound_to_the_version():
    chunks = [dataclasses.replace(c, version=4) for c in _chunks(version=3)]
    with pytest.raises(WeightVerificationError) as info:
        _add_all(WeightAssembler(KEY), chunks)
    assert info.value.field == "hmac"


def test_disagreeing_chunks_are_rejected():
    chunks = _chunks()
    asm = WeightAssembler(KEY)
    asm.add(chunks[0])
    with pytest.raises(WeightVerificationError) as info:
        asm.add(dataclasses.replace(chunks[1], total_bytes=len(PAYLOAD) + 1))
    assert info.value.field == "total_bytes"


def test_more_data_than_declared_is_rejected():
    chunks = _chunks(chunk_bytes=6000)  # 2 chunks
    asm = WeightAssembler(KEY)
    asm.add(dataclasses.replace(chunks[0], num_chunks=3))
    with pytest.raises(WeightVerificationError) as info:
        asm.add(dataclasses.replace(chunks[1], num_chunks=3, chunk_index=2, data=chunks[0].data))
    assert info.value.field == "data"


def test_stale_and_interleaved_versions():
    v1, v2, v3 = (_chunks(PAYLOAD + bytes([v]), v) for v in (1, 2, 3))
    asm = WeightAssembler(KEY)
    for a, b in zip(v1[:-1], v2[:-1], strict=True):  # interleaved
        assert asm.add(a) is None and asm.add(b) is None
    assert asm.add(v2[-1]) == PAYLOAD + bytes([2])
    assert asm.add(v1[-1]) is None  # older than the completed version: ignored
    assert asm.version == 2
    assert _add_all(asm, v3) == PAYLOAD + bytes([3])


def test_memory_is_bounded():
    asm = WeightAssembler(KEY, max_total_bytes=len(PAYLOAD) + 10)
    with pytest.raises(MessageError) as info:
        asm.add(_chunks(PAYLOAD * 2)[0])
    assert info.value.field == "total_bytes"
    old, new = _chunks(version=1), _chunks(PAYLOAD[:-1], version=2)
    asm.add(old[0])
    asm.add(new[0])  # no room for both: the older unfinished version is dropped
    assert _add_all(asm, old[1:]) is None  # and an older one never evicts the newer
    assert _add_all(asm, new[1:]) == PAYLOAD[:-1]


def test_empty_keys_are_refused():
    with pytest.raises(ValueError):
        WeightAssembler(b"")
    with pytest.raises(ValueError):
        sign_weights(b"x", 1, b"")
