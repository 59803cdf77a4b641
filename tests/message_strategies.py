"""Hypothesis strategies for rl_service.net.messages, built from the field specs.

A new message class is covered by every generic test in test_messages.py and
test_messages_hostile.py as soon as it is registered: :func:`messages` draws valid instances of
any class field by field, repairing the cross-field invariants random values would break.
"""

import math

import msgpack
import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from rl_service.net import messages as m
from rl_service.net.messages import (
    MESSAGE_TYPES,
    ArraySpec,
    InferenceReply,
    InferenceRequest,
    RolloutJob,
    RolloutResult,
    WeightChunk,
    encode,
    field_specs,
)

CLASSES = sorted(MESSAGE_TYPES.values(), key=lambda c: c.KIND)
SMALL = settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.too_slow])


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


def wire_dict(msg):
    """``msg`` as it goes on the wire, unpacked to plain msgpack values."""
    return msgpack.unpackb(encode(msg), raw=False)


def pack(obj):
    """``obj`` packed as the wire packs it (bin type for bytes)."""
    return msgpack.packb(obj, use_bin_type=True)


def sample_request(**kw):
    """A valid two-episode InferenceRequest; ``kw`` replaces fields."""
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


def sample_result(**kw):
    """A valid three-decision RolloutResult; ``kw`` replaces fields."""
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
