"""Tests of rl_service.net.messages: round trips, hostile payloads, the message envelope.

Strategies are built from the field specs, so a new message class is covered by every
generic test below as soon as it is registered.
Signed weight chunks are tested in test_weight_chunks.py.
"""

import copy
import dataclasses
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from rl_service.net import messages as m
from rl_service.net import specs as specs_module  # the field limits are read there
from rl_service.net import wire as wire_module  # the payload limit is read there
from rl_service.net.messages import (
    MESSAGE_TYPES,
    ArraySpec,
    FloatSpec,
    InferenceReply,
    InferenceRequest,
    MapSpec,
    Message,
    MessageError,
    RolloutJob,
    RolloutResult,
    WeightChunk,
    decode,
    encode,
    field_specs,
)

CLASSES = sorted(MESSAGE_TYPES.values(), key=lambda c: c.KIND)
SMALL = settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ----------------------------------------------------------------------------- strategies


def _value(draw, spec, dims):
    """Draws a valid value for one field spec; named dims take their size from ``dims``."""
    if isinstance(spec, m.IntSpec):
        if spec.choices:
            return draw(st.sampled_from(spec.choices))
        return draw(st.integers(spec.low, spec.high))
    if isinstance(spec, m.FloatSpec):
        lo = spec.low if math.isfinite(spec.low) else None
        hi = spec.high if math.isfinite(spec.high) else None
        return draw(st.floats(lo, hi, allow_nan=False, allow_infinity=False))
    if isinstance(spec, m.BoolSpec):
        return draw(st.booleans())
    if isinstance(spec, m.StrSpec):
        if spec.pattern:
            return draw(st.from_regex(spec.pattern, fullmatch=True))
        return draw(st.text(min_size=spec.min_len, max_size=12))
    if isinstance(spec, m.BytesSpec):
        return draw(st.binary(max_size=64))
    if isinstance(spec, m.ScalarSpec):
        ints = st.integers(m.INT64_MIN, m.INT64_MAX)
        floats = st.floats(allow_nan=False, allow_infinity=False)
        return draw(st.one_of(st.booleans(), ints, floats, st.text(max_size=8)))
    if isinstance(spec, m.TupleSpec):
        n = dims[spec.length] if spec.length else draw(st.integers(0, 4))
        return tuple(_value(draw, spec.item, dims) for _ in range(n))
    if isinstance(spec, m.MapSpec):
        keys = draw(st.lists(st.text(min_size=1, max_size=8), max_size=4, unique=True))
        return {k: _value(draw, spec.value, dims) for k in keys}
    if isinstance(spec, ArraySpec):
        dtype = np.dtype(spec.dtype)
        shape = tuple(
            draw(st.integers(1, 3)) if d is None else dims[d] if isinstance(d, str) else d
            for d in spec.shape
        )
        if dtype.kind == "f":
            elements = st.floats(
                spec.low, spec.high, width=dtype.itemsize * 8, allow_nan=False, allow_infinity=False
            )
        else:
            info = np.iinfo(dtype)
            lo = info.min if spec.low is None else max(info.min, int(spec.low))
            hi = info.max if spec.high is None else min(info.max, int(spec.high))
            elements = st.integers(lo, hi)
        return draw(hnp.arrays(dtype, shape, elements=elements))
    raise AssertionError(f"no strategy for {spec!r}: extend _value")


def _fix_decisions(draw, v):
    """Token rows: slots 0-2 used, 3..5 used in all, -1 with log-prob 0 after that."""
    tokens, logprobs = v["tokens"].copy(), v["logprobs"].copy()
    for row in range(tokens.shape[0]):
        used = draw(st.integers(3, 5))
        tokens[row, :used] = np.abs(tokens[row, :used])
        tokens[row, used:] = -1
        logprobs[row, used:] = 0
    return {**v, "tokens": tokens, "logprobs": logprobs}


def _fix_job(draw, v):
    g = v["group_indices"] or (0,)
    return {**v, "group_indices": tuple(sorted({i % v["group_size"] for i in g}))}


def _fix_request(draw, v):
    ids = tuple(f"{e}#{i}" for i, e in enumerate(v["episode_ids"]))
    instr = tuple(
        s or ("go to the sofa" if step == 0 else s)
        for s, step in zip(v["instructions"], v["step_index"], strict=True)
    )
    return {**v, "episode_ids": ids, "instructions": instr}


def _fix_reply(draw, v):
    return _fix_decisions(draw, {**v, "error": ""})


def _fix_chunk(draw, v):
    return {
        **v,
        "chunk_index": v["chunk_index"] % v["num_chunks"],
        "total_bytes": max(v["total_bytes"], len(v["data"])),
    }


# The cross-field invariants (``_check``) random field values would break, per class.
REPAIRS = {
    RolloutJob: _fix_job,
    RolloutResult: _fix_decisions,
    InferenceRequest: _fix_request,
    InferenceReply: _fix_reply,
    WeightChunk: _fix_chunk,
}


@st.composite
def messages(draw, cls):
    """Valid messages of ``cls``, drawn field by field from its specs."""
    specs = field_specs(cls)
    names = set()
    for spec in specs.values():
        if isinstance(spec, ArraySpec):
            names |= {d for d in spec.shape if isinstance(d, str)}
        elif isinstance(spec, m.TupleSpec) and spec.length:
            names.add(spec.length)
    dims = {name: draw(st.integers(1, 3)) for name in sorted(names)}
    values = {name: _value(draw, spec, dims) for name, spec in specs.items()}
    if cls in REPAIRS:
        values = REPAIRS[cls](draw, values)
    return cls(**values)


def _wire(msg):
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(obj):
    return msgpack.packb(obj, use_bin_type=True)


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


def _request(**kw):
    fields = dict(
        request_id="r1",
        worker_id="w1",
        episode_ids=("e0", "e1"),
        step_index=np.array([0, 4], np.int32),
        frames=np.zeros((2, 8, 6, 3), np.uint8),
        instructions=("find the chair", ""),
        prefix_len=3,
        sample=True,
        finished_episodes=("e9",),
    )
    return InferenceRequest(**{**fields, **kw})


def _result(**kw):
    t = 3
    fields = dict(
        job_id="j",
        iteration=2,
        seed=17,
        group_index=1,
        worker_id="w",
        task="vln",
        scene_hash="abc",
        instruction="walk past the table",
        tokens=np.array([[1, 2, 3, 4, 5], [1, 2, 3, 4, -1], [1, 2, 3, -1, -1]], np.int32),
        logprobs=np.array([[-0.1] * 5, [-0.2] * 4 + [0], [-0.3] * 3 + [0, 0]], np.float32),
        policy_versions=np.array([5, 5, 6], np.int64),
        events=np.array([0, m.EVENT_COLLISION | m.EVENT_STUCK, m.EVENT_STOP], np.uint8),
        frames=np.full((t, 4, 4, 3), 7, np.uint8),
        metrics={"sr": 1.0, "spl": 0.5},
        reward=0.75,
        reward_terms={"success": 1.0, "time": -0.25},
        success=True,
    )
    return RolloutResult(**{**fields, **kw})


def test_equality_compares_arrays_by_dtype_shape_and_values():
    a = _request()
    assert a == _request()
    assert a != _request(frames=np.ones((2, 8, 6, 3), np.uint8))
    assert a != _request(step_index=np.array([0, 5], np.int32))
    assert a != _request(frames=np.zeros((2, 8, 7, 3), np.uint8))
    assert a != _result()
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
        (lambda: _request(frames=np.zeros((2, 8, 6, 3), np.float32)), "frames.dtype"),
        (lambda: _request(frames=np.zeros((2, 8, 6, 4), np.uint8)), "frames.shape"),
        (lambda: _request(frames=np.zeros((3, 8, 6, 3), np.uint8)), "frames.shape"),
        (lambda: _request(episode_ids=("e0", "e0")), "episode_ids"),
        (lambda: _request(episode_ids=("e0",)), "step_index.shape"),
        (lambda: _request(instructions=("", "")), "instructions.0"),
        (lambda: _request(step_index=np.array([0, -1], np.int32)), "step_index"),
        (lambda: _request(prefix_len=4), "prefix_len"),
        (lambda: _request(sample=1), "sample"),
        (lambda: _request(worker_id=""), "worker_id"),
        (lambda: _request(frames=[[0]]), "frames"),
        (lambda: _result(tokens=np.zeros((0, 5), np.int32)), "logprobs.shape"),
        (lambda: _result(logprobs=np.full((3, 5), np.nan, np.float32)), "logprobs"),
        (lambda: _result(logprobs=np.array([[-np.inf] + [0] * 4] * 3, np.float32)), "logprobs"),
        (lambda: _result(logprobs=np.full((3, 5), 0.5, np.float32)), "logprobs"),
        (lambda: _result(logprobs=np.full((3, 5), -1, np.float32)), "logprobs"),
        (lambda: _result(tokens=np.full((3, 5), -1, np.int32)), "tokens"),
        (lambda: _result(events=np.array([0, 16, 0], np.uint8)), "events"),
        (lambda: _result(reward=math.inf), "reward"),
        (lambda: _result(metrics={"sr": math.nan}), "metrics.sr"),
        (lambda: _result(metrics={"": 1.0}), "metrics key"),
        (lambda: _result(seed=2**63), "seed"),
        (lambda: _result(iteration=True), "iteration"),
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
        _request(frames=np.zeros((2, 8, 6, 3), np.float32))
    assert str(info.value) == "InferenceRequest.frames.dtype: expected uint8, got float32"
    assert isinstance(info.value, ValueError)


def test_token_rows_with_a_gap_are_rejected():
    tokens = np.array([[1, 2, 3, -1, 5]] * 3, np.int32)
    with pytest.raises(MessageError, match="row 0") as info:
        _result(tokens=tokens, logprobs=np.zeros((3, 5), np.float32))
    assert info.value.field == "tokens"


# ----------------------------------------------------------------------------- hostile input


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@SMALL
@given(data=st.data())
def test_every_truncation_is_rejected(cls, data):
    blob = encode(data.draw(messages(cls)))
    for n in range(len(blob)):
        with pytest.raises(MessageError) as info:
            decode(blob[:n], cls)
        assert info.value.field == "payload"


@settings(max_examples=300, deadline=None)
@given(blob=st.binary(max_size=300))
def test_random_bytes_are_rejected(blob):
    with pytest.raises(MessageError):
        decode(blob)


_MSGPACK_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)


@settings(max_examples=200, deadline=None)
@given(obj=_MSGPACK_VALUES)
def test_random_msgpack_values_are_rejected(obj):
    with pytest.raises(MessageError):
        decode(_pack(obj))


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_any_field_replaced_by_any_value_decodes_or_raises_message_error(cls, data):
    wire = _wire(data.draw(messages(cls)))
    name = data.draw(st.sampled_from(sorted(field_specs(cls))))
    wire[name] = data.draw(_MSGPACK_VALUES)
    try:
        assert isinstance(decode(_pack(wire)), cls)
    except MessageError as e:  # a cross-field check may name the field the value clashes with
        assert e.field.split(".")[0].split(" ")[0] in field_specs(cls)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@SMALL
@given(data=st.data())
def test_envelope_errors_name_their_field(cls, data):
    wire = _wire(data.draw(messages(cls)))
    other = next(c for c in CLASSES if c is not cls)

    def field_of(obj, expected=None):
        with pytest.raises(MessageError) as info:
            decode(_pack(obj), expected)
        return info.value.field

    assert field_of({**wire, "schema": m.SCHEMA_VERSION + 1}) == "schema"
    assert field_of({**wire, "schema": m.SCHEMA_VERSION - 1}) == "schema"
    assert field_of({**wire, "schema": str(m.SCHEMA_VERSION)}) == "schema"
    assert field_of({**wire, "schema": True}) == "schema"
    assert field_of({k: v for k, v in wire.items() if k != "schema"}) == "schema"
    assert field_of({**wire, "kind": "no_such_kind"}) == "kind"
    assert field_of({**wire, "kind": 3}) == "kind"
    assert field_of(wire, other) == "kind"
    assert field_of([wire]) == "payload"
    for name in field_specs(cls):
        assert field_of({k: v for k, v in wire.items() if k != name}) == name
    assert field_of({**wire, "surplus": 1}) == "surplus"
    with pytest.raises(MessageError) as info:
        decode("not bytes")  # type: ignore[arg-type]
    assert info.value.field == "payload"


ARRAY_FIELDS = [
    (cls, name, spec)
    for cls in CLASSES
    for name, spec in field_specs(cls).items()
    if isinstance(spec, ArraySpec)
]


ARRAY_FIELDS_OF = {cls: [(n, s) for c, n, s in ARRAY_FIELDS if c is cls] for cls in CLASSES}


@pytest.mark.parametrize(
    ("cls", "name", "spec"), ARRAY_FIELDS, ids=[f"{c.__name__}.{n}" for c, n, _ in ARRAY_FIELDS]
)
@SMALL
@given(data=st.data())
def test_bad_arrays_are_rejected_naming_the_field(cls, name, spec, data):
    wire = _wire(data.draw(messages(cls)))
    arr = wire[name]

    def field_of(value):
        with pytest.raises(MessageError) as info:
            decode(_pack({**wire, name: value}), cls)
        return info.value.field

    other = "float64" if spec.dtype != "float64" else "int16"
    assert field_of({**arr, "dtype": other}) == f"{name}.dtype"
    assert field_of({**arr, "dtype": 7}) == f"{name}.dtype"
    assert field_of({**arr, "shape": [*arr["shape"], 1]}) == f"{name}.shape"
    assert field_of({**arr, "shape": [-1] * len(arr["shape"])}) == f"{name}.shape"
    assert field_of({**arr, "shape": "3"}) == f"{name}.shape"
    assert field_of({**arr, "data": arr["data"] + b"\0"}) == f"{name}.data"
    assert field_of({**arr, "data": arr["data"][:-1]}) == f"{name}.data"
    assert field_of({**arr, "data": "text"}) == f"{name}.data"
    assert field_of({k: v for k, v in arr.items() if k != "data"}) == name
    assert field_of({**arr, "extra": 1}) == name
    assert field_of(arr["data"]) == name
    fixed = [i for i, d in enumerate(spec.shape) if isinstance(d, int)]
    for i in fixed:  # a wrong fixed dim, with matching data length
        shape = list(arr["shape"])
        shape[i] += 1
        nbytes = math.prod(shape) * np.dtype(spec.dtype).itemsize
        assert field_of({**arr, "shape": shape, "data": b"\0" * nbytes}) == f"{name}.shape"
    if np.dtype(spec.dtype).kind == "f":
        for bad in (np.nan, np.inf, -np.inf):
            values = np.frombuffer(arr["data"], np.dtype(spec.dtype).newbyteorder("<")).copy()
            values[0] = bad  # one bad element, in a slot no other check looks at
            assert field_of({**arr, "data": values.tobytes()}) == name
    # An array over the byte limit, which all the other arrays of the message stay within.
    limit = max(len(v["data"]) for k, v in wire.items() if k in dict(ARRAY_FIELDS_OF[cls]))
    shape = list(arr["shape"])
    free = next(i for i, d in enumerate(spec.shape) if not isinstance(d, int))
    shape[free] = limit + 1
    big = {**arr, "shape": shape, "data": bytes(math.prod(shape) * np.dtype(spec.dtype).itemsize)}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(specs_module, "MAX_ARRAY_BYTES", limit)
        decode(_pack(wire), cls)  # the limit itself is fine
        assert field_of(big) == name


def test_named_dims_must_agree_on_the_wire():
    wire = _wire(_result())
    wire["frames"] = {**wire["frames"], "shape": [2, 4, 4, 3], "data": b"\0" * 96}
    with pytest.raises(MessageError, match="expected T = 3") as info:
        decode(_pack(wire))
    assert info.value.field == "frames.shape"


FLOAT_FIELDS = [
    (cls, name, spec)
    for cls in CLASSES
    for name, spec in field_specs(cls).items()
    if isinstance(spec, (FloatSpec, MapSpec))
]


@pytest.mark.parametrize(
    ("cls", "name", "spec"), FLOAT_FIELDS, ids=[f"{c.__name__}.{n}" for c, n, _ in FLOAT_FIELDS]
)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@SMALL
@given(data=st.data())
def test_non_finite_floats_are_rejected(cls, name, spec, bad, data):
    wire = _wire(data.draw(messages(cls)))
    value, field = (bad, name) if isinstance(spec, FloatSpec) else ({"k": bad}, f"{name}.k")
    with pytest.raises(MessageError) as info:
        decode(_pack({**wire, name: value}), cls)
    assert info.value.field == field


def test_payload_over_the_limit_is_rejected(monkeypatch):
    blob = _result().encode()
    monkeypatch.setattr(wire_module, "MAX_PAYLOAD_BYTES", len(blob) - 1)
    with pytest.raises(MessageError) as info:
        decode(blob)
    assert info.value.field == "payload"


def test_huge_declared_lengths_do_not_allocate():
    # msgpack headers claiming 2**32-1 items / bytes with nothing behind them.
    for blob in (b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff"):
        with pytest.raises(MessageError):
            decode(blob)
    wire = _wire(_request())
    wire["frames"]["shape"] = [2**31 - 1, 2**31 - 1, 2**31 - 1, 3]
    with pytest.raises(MessageError) as info:
        decode(_pack(wire))
    assert info.value.field == "frames"


def test_decode_dispatches_by_kind():
    blob = _request().encode()
    assert type(decode(blob)) is InferenceRequest
    assert type(Message.decode(blob)) is InferenceRequest
    assert type(decode(blob, Message)) is InferenceRequest
    with pytest.raises(MessageError) as info:
        RolloutResult.decode(blob)
    assert info.value.field == "kind"
    assert str(info.value) == "kind: expected 'rollout_result', got str 'inference_request'"


def test_message_error_can_be_copied():  # __reduce__, also what multiprocessing uses
    err = copy.copy(MessageError("frames.dtype", "expected uint8", "X"))
    assert (err.field, err.detail, err.owner, str(err)) == (
        "frames.dtype",
        "expected uint8",
        "X",
        "X.frames.dtype: expected uint8",
    )


def test_messages_reexports_the_wire_codec():
    assert [name for name in m.__all__ if not hasattr(m, name)] == []
    for name in ("Message", "MessageError", "MESSAGE_TYPES", "encode", "decode", "ArraySpec"):
        assert getattr(m, name) is getattr(wire_module, name)
