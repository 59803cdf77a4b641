"""Tests of rl_service.net.messages: round trips, equality and the construction checks.

Hostile payloads (truncations, random bytes and values, bad envelopes and arrays, limits) are
in test_messages_hostile.py; the strategies both use, in message_strategies.py.
Signed weight chunks are tested in test_weight_chunks.py.
"""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rl_service.net import messages as m
from rl_service.net.messages import (
    MESSAGE_TYPES,
    ArraySpec,
    InferenceReply,
    Message,
    MessageError,
    RolloutJob,
    WeightChunk,
    decode,
    encode,
    field_specs,
)
from tests.message_strategies import CLASSES, messages, sample_request, sample_result

# ----------------------------------------------------------------------------- round trips


def _all_subclasses(cls):
    for sub in cls.__subclasses__():
        yield sub
        yield from _all_subclasses(sub)


def test_registry_covers_every_message_class():
    assert set(_all_subclasses(Message)) == set(MESSAGE_TYPES.values())
    assert set(MESSAGE_TYPES) == {
        "rollout_job",
        "rollout_result",
        "job_failure",
        "inference_request",
        "inference_reply",
        "weight_chunk",
        "announcement",
        "status_record",
    }
    for kind, cls in MESSAGE_TYPES.items():
        assert cls.KIND == kind
        assert dataclasses.is_dataclass(cls)
        assert set(field_specs(cls)) == {f.name for f in dataclasses.fields(cls)}
        assert dataclasses.fields(cls)[0].name  # every class has fields


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_round_trip(cls, data):
    msg = data.draw(messages(cls))
    blob = encode(msg)
    back = decode(blob)
    assert type(back) is cls
    assert back == msg
    assert cls.decode(msg.encode()) == msg
    assert encode(back) == blob
    for name, spec in field_specs(cls).items():
        if isinstance(spec, ArraySpec):
            arr = getattr(back, name)
            assert arr.flags.writeable and arr.dtype == np.dtype(spec.dtype)
            assert arr.shape == getattr(msg, name).shape


def test_equality_compares_arrays_by_dtype_shape_and_values():
    a = sample_request()
    assert a == sample_request()
    assert a != sample_request(frames=np.ones((2, 8, 6, 3), np.uint8))
    assert a != sample_request(step_index=np.array([0, 5], np.int32))
    assert a != sample_request(frames=np.zeros((2, 8, 7, 3), np.uint8))
    assert a != sample_result()
    with pytest.raises(TypeError):
        hash(a)


def test_failure_reply():
    reply = InferenceReply.failure("r1", "unknown episode e3")
    assert not reply.ok and reply.tokens.shape == (0, 5) and reply.logprobs.shape == (0, 5)
    assert decode(reply.encode(), InferenceReply) == reply
    ok = InferenceReply("r1", 3, np.zeros((1, 5), np.int32), np.zeros((1, 5), np.float32))
    assert ok.ok


def test_event_names_cover_the_mask():
    assert sorted(m.EVENT_NAMES) == [1, 2, 4, 8]
    assert sum(m.EVENT_NAMES) == m.EVENT_MASK


# ----------------------------------------------------------------------------- construction


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: sample_request(frames=np.zeros((2, 8, 6, 3), np.float32)), "frames.dtype"),
        (lambda: sample_request(frames=np.zeros((2, 8, 6, 4), np.uint8)), "frames.shape"),
        (lambda: sample_request(frames=np.zeros((3, 8, 6, 3), np.uint8)), "frames.shape"),
        (lambda: sample_request(episode_ids=("e0", "e0")), "episode_ids"),
        (lambda: sample_request(episode_ids=("e0",)), "step_index.shape"),
        (lambda: sample_request(instructions=("", "")), "instructions.0"),
        (lambda: sample_request(step_index=np.array([0, -1], np.int32)), "step_index"),
        (lambda: sample_request(prefix_len=4), "prefix_len"),
        (lambda: sample_request(sample=1), "sample"),
        (lambda: sample_request(worker_id=""), "worker_id"),
        (lambda: sample_request(frames=[[0]]), "frames"),
        (lambda: sample_result(tokens=np.zeros((0, 5), np.int32)), "logprobs.shape"),
        (lambda: sample_result(logprobs=np.full((3, 5), np.nan, np.float32)), "logprobs"),
        (
            lambda: sample_result(logprobs=np.array([[-np.inf] + [0] * 4] * 3, np.float32)),
            "logprobs",
        ),
        (lambda: sample_result(logprobs=np.full((3, 5), 0.5, np.float32)), "logprobs"),
        (lambda: sample_result(logprobs=np.full((3, 5), -1, np.float32)), "logprobs"),
        (lambda: sample_result(tokens=np.full((3, 5), -1, np.int32)), "tokens"),
        (lambda: sample_result(events=np.array([0, 16, 0], np.uint8)), "events"),
        (lambda: sample_result(reward=math.inf), "reward"),
        (lambda: sample_result(metrics={"sr": math.nan}), "metrics.sr"),
        (lambda: sample_result(metrics={"": 1.0}), "metrics key"),
        (lambda: sample_result(seed=2**63), "seed"),
        (lambda: sample_result(iteration=True), "iteration"),
        (lambda: InferenceReply.failure("r", ""), "tokens.shape"),
        (lambda: RolloutJob("j", 0, 1, "vln", "s", "h", 4, (1, 4), 0, 3, True), "group_indices"),
        (lambda: RolloutJob("j", 0, 1, "vln", "s", "h", 4, (), 0, 3, True), "group_indices"),
        (
            lambda: RolloutJob("j", 0, 1, "vln", "s", "h", 4, (0,), 0, 3, True, "ab" * 31),
            "codebook_hash",
        ),
        (lambda: m.JobFailure("j", 0, 1, "w0", ""), "error"),
        (lambda: WeightChunk(1, 2, 2, 10, "0" * 64, "", b""), "chunk_index"),
        (lambda: WeightChunk(1, 0, 2, 1, "0" * 64, "", b"ab"), "data"),
        (lambda: WeightChunk(1, 0, 1, 0, "0" * 63, "", b""), "sha256"),
        (lambda: m.StatusRecord("learner", "l0", 0, 1.0, {"x": [1]}), "metrics.x"),
    ],
)
def test_bad_messages_cannot_be_built(make, field):
    with pytest.raises(MessageError) as info:
        make()
    assert info.value.field == field
    assert str(info.value).startswith(f"{info.value.owner}.{field}: expected")


def test_error_message_says_expected_and_got():
    with pytest.raises(MessageError) as info:
        sample_request(frames=np.zeros((2, 8, 6, 3), np.float32))
    assert str(info.value) == "InferenceRequest.frames.dtype: expected uint8, got float32"
    assert isinstance(info.value, ValueError)


def test_token_rows_with_a_gap_are_rejected():
    tokens = np.array([[1, 2, 3, -1, 5]] * 3, np.int32)
    with pytest.raises(MessageError, match="row 0") as info:
        sample_result(tokens=tokens, logprobs=np.zeros((3, 5), np.float32))
    assert info.value.field == "tokens"
