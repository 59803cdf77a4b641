"""Hostile input to rl_service.net.messages: every malformed payload raises MessageError.

Truncations, random bytes and msgpack values, fields replaced by any value, envelope errors,
bad and disagreeing arrays, non-finite floats, payloads over the limit and huge declared
lengths; for every registered message class (strategies in message_strategies.py).
"""

import copy
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rl_service.net import messages as m
from rl_service.net import specs as specs_module  # the field limits are read there
from rl_service.net import wire as wire_module  # the payload limit is read there
from rl_service.net.messages import (
    ArraySpec,
    FloatSpec,
    InferenceRequest,
    MapSpec,
    Message,
    MessageError,
    RolloutResult,
    decode,
    encode,
    field_specs,
)
from tests.message_strategies import (
    CLASSES,
    SMALL,
    messages,
    pack,
    sample_request,
    sample_result,
    wire_dict,
)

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
        decode(pack(obj))


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_any_field_replaced_by_any_value_decodes_or_raises_message_error(cls, data):
    wire = wire_dict(data.draw(messages(cls)))
    name = data.draw(st.sampled_from(sorted(field_specs(cls))))
    wire[name] = data.draw(_MSGPACK_VALUES)
    try:
        assert isinstance(decode(pack(wire)), cls)
    except MessageError as e:  # a cross-field check may name the field the value clashes with
        assert e.field.split(".")[0].split(" ")[0] in field_specs(cls)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@SMALL
@given(data=st.data())
def test_envelope_errors_name_their_field(cls, data):
    wire = wire_dict(data.draw(messages(cls)))
    other = next(c for c in CLASSES if c is not cls)

    def field_of(obj, expected=None):
        with pytest.raises(MessageError) as info:
            decode(pack(obj), expected)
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
    wire = wire_dict(data.draw(messages(cls)))
    arr = wire[name]

    def field_of(value):
        with pytest.raises(MessageError) as info:
            decode(pack({**wire, name: value}), cls)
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
        decode(pack(wire), cls)  # the limit itself is fine
        assert field_of(big) == name


def test_named_dims_must_agree_on_the_wire():
    wire = wire_dict(sample_result())
    wire["frames"] = {**wire["frames"], "shape": [2, 4, 4, 3], "data": b"\0" * 96}
    with pytest.raises(MessageError, match="expected T = 3") as info:
        decode(pack(wire))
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
    wire = wire_dict(data.draw(messages(cls)))
    value, field = (bad, name) if isinstance(spec, FloatSpec) else ({"k": bad}, f"{name}.k")
    with pytest.raises(MessageError) as info:
        decode(pack({**wire, name: value}), cls)
    assert info.value.field == field


def test_payload_over_the_limit_is_rejected(monkeypatch):
    blob = sample_result().encode()
    monkeypatch.setattr(wire_module, "MAX_PAYLOAD_BYTES", len(blob) - 1)
    with pytest.raises(MessageError) as info:
        decode(blob)
    assert info.value.field == "payload"


def test_huge_declared_lengths_do_not_allocate():
    # msgpack headers claiming 2**32-1 items / bytes with nothing behind them.
    for blob in (b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff"):
        with pytest.raises(MessageError):
            decode(blob)
    wire = wire_dict(sample_request())
    wire["frames"]["shape"] = [2**31 - 1, 2**31 - 1, 2**31 - 1, 3]
    with pytest.raises(MessageError) as info:
        decode(pack(wire))
    assert info.value.field == "frames"


def test_decode_dispatches_by_kind():
    blob = sample_request().encode()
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
