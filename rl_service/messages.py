"""Wire message schemas: the one place where the layout of a navrl payload is defined.

Every message that crosses zenoh is a frozen dataclass defined here and travels as a msgpack
map ``{"schema": SCHEMA_VERSION, "kind": <kind>, <field>: <value>, ...}``. A numpy array
travels as ``{"dtype": "uint8", "shape": [...], "data": <bytes>}`` (C order, little-endian).
Nothing is ever pickled.

Each field declares a spec (``int_field``, ``array_field``, ...). The specs validate a message
when it is built, so a bad message can never be sent, and when it is decoded, where any input
that does not match raises :class:`MessageError` naming the field, and nothing else. A
string in an array shape (``("T", "H", "W", 3)``) is a named dim: all the fields of a
message that name the same dim must have the same size along it.

Offers:
    SCHEMA_VERSION, MAX_ARRAY_BYTES, MAX_PAYLOAD_BYTES: wire version and size limits.
    MessageError, WeightVerificationError: the errors that bad input raises.
    EVENT_STOP, EVENT_STUCK, EVENT_COLLISION, EVENT_LARGE_TURN, EVENT_NAMES: the event bits
        of ``RolloutResult.events``.
    Message: the base class, with ``msg.encode()`` and ``Cls.decode(data)``.
    RolloutJob, RolloutResult, InferenceRequest, InferenceReply, WeightChunk, StatusRecord:
        the messages; MESSAGE_TYPES maps each ``kind`` to its class.
    encode, decode: message <-> bytes.
    sign_weights, split_weights, WeightAssembler: signed, chunked transfer of weights.
    int_field, float_field, bool_field, str_field, bytes_field, tuple_field, map_field,
        array_field, field_specs: the field specs, for new messages and for tests.
"""

import dataclasses
import hashlib
import hmac
import math
import re
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, ClassVar, TypeVar, overload

import msgpack
import numpy as np

SCHEMA_VERSION = 1
MAX_ARRAY_BYTES = 64 * 2**20  # default limit of one array or bytes field
MAX_PAYLOAD_BYTES = 256 * 2**20  # limit of one encoded message
MAX_STR_LEN = 2**16  # default limit of one str field, in characters
MAX_ITEMS = 2**16  # limit of the entries of one tuple or map field

EVENT_STOP = 1  # the policy emitted stop
EVENT_STUCK = 2  # the robot did not move although commanded to
EVENT_COLLISION = 4  # the robot touched an obstacle
EVENT_LARGE_TURN = 8  # the decision turned by a large angle
EVENT_NAMES = {
    EVENT_STOP: "stop",
    EVENT_STUCK: "stuck",
    EVENT_COLLISION: "collision",
    EVENT_LARGE_TURN: "large_turn",
}
EVENT_MASK = EVENT_STOP | EVENT_STUCK | EVENT_COLLISION | EVENT_LARGE_TURN

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
_HEX64 = "[0-9a-f]{64}"


class MessageError(ValueError):
    """A payload or a message that does not match its schema.

    Attributes:
        field: Dotted path of the offending field (``"frames.dtype"``, ``"metrics.sr"``), or
            ``"payload"``, ``"schema"``, ``"kind"`` for the envelope.
        detail: What was expected and what arrived.
        owner: Name of the message class, ``""`` when not known yet.
    """

    def __init__(self, field: str, detail: str, owner: str = "") -> None:
        self.field = field
        self.detail = detail
        self.owner = owner
        super().__init__(f"{owner}.{field}: {detail}" if owner else f"{field}: {detail}")

    def __reduce__(self) -> tuple:
        return type(self), (self.field, self.detail, self.owner)


class WeightVerificationError(MessageError):
    """Weights whose sha256 or HMAC does not match, or whose chunks disagree."""


def _got(value: Any) -> str:
    """Describes an arrived value in a few characters, for error messages."""
    if isinstance(value, (bool, int, float, np.number)):
        return f"{type(value).__name__} {value!r}"
    if isinstance(value, str):
        return f"str {value[:40]!r}" + ("..." if len(value) > 40 else "")
    if isinstance(value, (bytes, bytearray)):
        return f"{type(value).__name__} of length {len(value)}"
    return type(value).__name__


# ----------------------------------------------------------------------------- field specs


class _Spec:
    """Validates a field: ``check`` a Python value, ``to_wire`` / ``from_wire`` for msgpack."""

    def check(self, value: Any, path: str) -> Any:
        """Returns ``value`` normalised (e.g. list -> tuple), or raises MessageError."""
        raise NotImplementedError

    def to_wire(self, value: Any) -> Any:
        """Returns the msgpack-able form of a checked value."""
        return value

    def from_wire(self, obj: Any, path: str) -> Any:
        """Returns the value for the constructor from its msgpack form."""
        return self.check(obj, path)


@dataclasses.dataclass(frozen=True)
class IntSpec(_Spec):
    """An int (not a bool) in ``[low, high]``, optionally one of ``choices``."""

    low: int = INT64_MIN
    high: int = INT64_MAX
    choices: tuple[int, ...] | None = None

    def check(self, value: Any, path: str) -> int:  # noqa: D102
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise MessageError(path, f"expected int, got {_got(value)}")
        value = int(value)
        if self.choices is not None and value not in self.choices:
            raise MessageError(path, f"expected one of {list(self.choices)}, got {value}")
        if not self.low <= value <= self.high:
            raise MessageError(path, f"expected int in [{self.low}, {self.high}], got {value}")
        return value


@dataclasses.dataclass(frozen=True)
class FloatSpec(_Spec):
    """A finite float in ``[low, high]``; ints are accepted and converted."""

    low: float = -math.inf
    high: float = math.inf

    def check(self, value: Any, path: str) -> float:  # noqa: D102
        if isinstance(value, (bool, np.bool_)) or not isinstance(
            value, (float, int, np.floating, np.integer)
        ):
            raise MessageError(path, f"expected float, got {_got(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise MessageError(path, f"expected a finite float, got {value}")
        if not self.low <= value <= self.high:
            raise MessageError(path, f"expected float in [{self.low}, {self.high}], got {value}")
        return value


@dataclasses.dataclass(frozen=True)
class BoolSpec(_Spec):
    """A bool."""

    def check(self, value: Any, path: str) -> bool:  # noqa: D102
        if not isinstance(value, (bool, np.bool_)):
            raise MessageError(path, f"expected bool, got {_got(value)}")
        return bool(value)


@dataclasses.dataclass(frozen=True)
class StrSpec(_Spec):
    """A UTF-8 str of ``min_len..max_len`` characters, optionally matching ``pattern``."""

    min_len: int = 0
    max_len: int = MAX_STR_LEN
    pattern: str | None = None

    def check(self, value: Any, path: str) -> str:  # noqa: D102
        if not isinstance(value, str):
            raise MessageError(path, f"expected str, got {_got(value)}")
        if not self.min_len <= len(value) <= self.max_len:
            raise MessageError(
                path, f"expected {self.min_len}..{self.max_len} characters, got {len(value)}"
            )
        if self.pattern is not None and re.fullmatch(self.pattern, value) is None:
            raise MessageError(path, f"expected a str matching {self.pattern}, got {_got(value)}")
        try:
            value.encode("utf-8")
        except UnicodeEncodeError as e:
            raise MessageError(path, f"expected UTF-8 encodable str, got {e.reason}") from None
        return value


@dataclasses.dataclass(frozen=True)
class BytesSpec(_Spec):
    """Raw bytes of at most ``max_bytes`` (default ``MAX_ARRAY_BYTES``)."""

    max_bytes: int | None = None

    def check(self, value: Any, path: str) -> bytes:  # noqa: D102
        if not isinstance(value, (bytes, bytearray, memoryview)):
            raise MessageError(path, f"expected bytes, got {_got(value)}")
        value = bytes(value)
        limit = MAX_ARRAY_BYTES if self.max_bytes is None else self.max_bytes
        if len(value) > limit:
            raise MessageError(path, f"expected at most {limit} bytes, got {len(value)}")
        return value


@dataclasses.dataclass(frozen=True)
class ScalarSpec(_Spec):
    """Any of bool, int, float (finite), str: the values of a flat metrics map."""

    def check(self, value: Any, path: str) -> bool | int | float | str:  # noqa: D102
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        if isinstance(value, (int, np.integer)):
            return IntSpec().check(value, path)
        if isinstance(value, (float, np.floating)):
            return FloatSpec().check(value, path)
        if isinstance(value, str):
            return StrSpec().check(value, path)
        raise MessageError(path, f"expected bool, int, float or str, got {_got(value)}")


@dataclasses.dataclass(frozen=True)
class TupleSpec(_Spec):
    """A tuple of ``item`` values (a list on the wire); ``length`` names its dim."""

    item: _Spec
    length: str | None = None
    max_len: int = MAX_ITEMS

    def check(self, value: Any, path: str) -> tuple:  # noqa: D102
        if not isinstance(value, (tuple, list)):
            raise MessageError(path, f"expected a tuple, got {_got(value)}")
        if len(value) > self.max_len:
            raise MessageError(path, f"expected at most {self.max_len} items, got {len(value)}")
        return tuple(self.item.check(v, f"{path}.{i}") for i, v in enumerate(value))

    def to_wire(self, value: tuple) -> list:  # noqa: D102
        return [self.item.to_wire(v) for v in value]


@dataclasses.dataclass(frozen=True)
class MapSpec(_Spec):
    """A dict from non-empty str keys to ``value`` values; the copy is the message's own."""

    value: _Spec
    max_len: int = MAX_ITEMS

    def check(self, value: Any, path: str) -> dict:  # noqa: D102
        if not isinstance(value, dict):
            raise MessageError(path, f"expected a map, got {_got(value)}")
        if len(value) > self.max_len:
            raise MessageError(path, f"expected at most {self.max_len} items, got {len(value)}")
        out = {}
        for k, v in value.items():
            key = StrSpec(min_len=1, max_len=256).check(k, f"{path} key")
            out[key] = self.value.check(v, f"{path}.{key[:64]}")
        return out


@dataclasses.dataclass(frozen=True)
class ArraySpec(_Spec):
    """A numpy array of ``dtype`` whose shape matches ``shape``.

    ``shape`` holds one entry per dim: an int is a fixed size, a str a named dim (equal in
    all fields of the message naming it), None any size. Float arrays must be finite; values
    must lie in ``[low, high]`` where given; the array must fit in ``max_bytes`` (default
    ``MAX_ARRAY_BYTES``). Decoded arrays are the message's own, writable copies.
    """

    dtype: str
    shape: tuple[int | str | None, ...]
    max_bytes: int | None = None
    low: float | None = None
    high: float | None = None

    def _limit(self) -> int:
        return MAX_ARRAY_BYTES if self.max_bytes is None else self.max_bytes

    def _check_shape(self, shape: tuple[int, ...], path: str) -> None:
        want = "[" + ", ".join("*" if d is None else str(d) for d in self.shape) + "]"
        if len(shape) != len(self.shape) or any(
            isinstance(d, int) and d != s for d, s in zip(self.shape, shape, strict=True)
        ):
            raise MessageError(f"{path}.shape", f"expected {want}, got {list(shape)}")

    def check(self, value: Any, path: str) -> np.ndarray:  # noqa: D102
        if not isinstance(value, np.ndarray):
            raise MessageError(path, f"expected a numpy array of {self.dtype}, got {_got(value)}")
        if value.dtype != np.dtype(self.dtype):
            raise MessageError(f"{path}.dtype", f"expected {self.dtype}, got {value.dtype}")
        self._check_shape(value.shape, path)
        if value.nbytes > self._limit():
            raise MessageError(path, f"expected at most {self._limit()} bytes, got {value.nbytes}")
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            raise MessageError(path, "expected finite values, got NaN or inf")
        if value.size and self.low is not None and value.min() < self.low:
            raise MessageError(path, f"expected values >= {self.low}, got {value.min()}")
        if value.size and self.high is not None and value.max() > self.high:
            raise MessageError(path, f"expected values <= {self.high}, got {value.max()}")
        return value

    def to_wire(self, value: np.ndarray) -> dict:  # noqa: D102
        wire = value.astype(np.dtype(self.dtype).newbyteorder("<"), copy=False)
        return {"dtype": self.dtype, "shape": list(value.shape), "data": wire.tobytes()}

    def from_wire(self, obj: Any, path: str) -> np.ndarray:  # noqa: D102
        if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
            raise MessageError(path, f"expected a map {{dtype, shape, data}}, got {_got(obj)}")
        if obj["dtype"] != self.dtype:
            raise MessageError(f"{path}.dtype", f"expected {self.dtype}, got {_got(obj['dtype'])}")
        shape = obj["shape"]
        if not isinstance(shape, list) or not all(type(d) is int and 0 <= d < 2**31 for d in shape):
            raise MessageError(f"{path}.shape", f"expected a list of sizes, got {_got(shape)}")
        self._check_shape(tuple(shape), path)
        dtype = np.dtype(self.dtype)
        nbytes = math.prod(shape) * dtype.itemsize
        if nbytes > self._limit():
            raise MessageError(path, f"expected at most {self._limit()} bytes, got {nbytes}")
        data = obj["data"]
        if not isinstance(data, bytes) or len(data) != nbytes:
            raise MessageError(
                f"{path}.data", f"expected {nbytes} bytes for {self.dtype}{shape}, got {_got(data)}"
            )
        wire = np.frombuffer(data, dtype=dtype.newbyteorder("<"))
        return wire.reshape(shape).astype(dtype)  # a writable copy in native byte order


def _field(spec: _Spec, default: Any = dataclasses.MISSING) -> Any:
    return dataclasses.field(default=default, metadata={"spec": spec})


def int_field(low: int = INT64_MIN, high: int = INT64_MAX, choices: tuple[int, ...] | None = None):
    """A dataclass field holding an int; see :class:`IntSpec`."""
    return _field(IntSpec(low, high, choices))


def float_field(low: float = -math.inf, high: float = math.inf):
    """A dataclass field holding a finite float; see :class:`FloatSpec`."""
    return _field(FloatSpec(low, high))


def bool_field():
    """A dataclass field holding a bool."""
    return _field(BoolSpec())


def str_field(min_len: int = 0, pattern: str | None = None, default: Any = dataclasses.MISSING):
    """A dataclass field holding a str; see :class:`StrSpec`."""
    return _field(StrSpec(min_len=min_len, pattern=pattern), default)


def bytes_field(max_bytes: int | None = None):
    """A dataclass field holding bytes; see :class:`BytesSpec`."""
    return _field(BytesSpec(max_bytes))


def tuple_field(item: _Spec, length: str | None = None):
    """A dataclass field holding a tuple of ``item``; see :class:`TupleSpec`."""
    return _field(TupleSpec(item, length))


def map_field(value: _Spec):
    """A dataclass field holding a dict from str to ``value``; see :class:`MapSpec`."""
    return _field(MapSpec(value))


def array_field(dtype: str, shape: tuple[int | str | None, ...], **kw: Any):
    """A dataclass field holding a numpy array; see :class:`ArraySpec` for ``kw``."""
    return _field(ArraySpec(dtype, shape, **kw))


_ID = StrSpec(min_len=1, max_len=256)


def id_field():
    """A dataclass field holding an id: a str of 1..256 characters."""
    return _field(_ID)


_PREFIX_LEN = (1, 2, 3)  # RVQ levels decoded: prefix length L


def field_specs(cls: type) -> dict[str, _Spec]:
    """Returns the spec of each field of a message class, in field order."""
    specs = {f.name: f.metadata.get("spec") for f in dataclasses.fields(cls)}
    missing = [name for name, spec in specs.items() if spec is None]
    if missing:
        raise TypeError(f"{cls.__name__}: fields {missing} have no spec (use int_field etc.)")
    return specs  # type: ignore[return-value]


# ----------------------------------------------------------------------------- messages

MESSAGE_TYPES: dict[str, type["Message"]] = {}
M = TypeVar("M", bound="Message")


@contextmanager
def _owned(owner: str) -> Iterator[None]:
    """Adds the message class name to a MessageError raised inside."""
    try:
        yield
    except MessageError as e:
        if e.owner:
            raise
        raise type(e)(e.field, e.detail, owner) from None


class Message:
    """Base of the wire messages: validation, array-aware equality, encode and decode.

    A message is a frozen dataclass subclass declared with its wire kind::

        @dataclasses.dataclass(frozen=True, eq=False, repr=False)
        class Ping(Message, kind="ping"):
            seq: int = int_field(low=0)

    and is registered in MESSAGE_TYPES. Validation runs in ``__post_init__``: every field
    against its spec, named dims across fields, then the class's own ``_check``.
    """

    KIND: ClassVar[str]

    def __init_subclass__(cls, kind: str, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if kind in MESSAGE_TYPES:
            raise TypeError(f"message kind {kind!r} is already {MESSAGE_TYPES[kind].__name__}")
        cls.KIND = kind
        MESSAGE_TYPES[kind] = cls

    def __post_init__(self) -> None:
        with _owned(type(self).__name__):
            specs = field_specs(type(self))
            for name, spec in specs.items():
                object.__setattr__(self, name, spec.check(getattr(self, name), name))
            self._check_dims(specs)
            self._check()

    def _check_dims(self, specs: dict[str, _Spec]) -> None:
        seen: dict[str, tuple[int, str]] = {}
        for name, spec in specs.items():
            if isinstance(spec, ArraySpec):
                pairs, path = (
                    zip(spec.shape, getattr(self, name).shape, strict=True),
                    f"{name}.shape",
                )
            elif isinstance(spec, TupleSpec) and spec.length is not None:
                pairs, path = [(spec.length, len(getattr(self, name)))], name
            else:
                continue
            for dim, size in pairs:
                if isinstance(dim, str):
                    size0, name0 = seen.setdefault(dim, (size, name))
                    if size != size0:
                        raise MessageError(
                            path, f"expected {dim} = {size0} (from {name0}), got {size}"
                        )

    def _check(self) -> None:
        """Cross-field checks of a subclass; raises MessageError."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, n), getattr(other, n)) for n in field_specs(type(self)))

    def __repr__(self) -> str:
        def short(v: Any) -> str:
            if isinstance(v, np.ndarray):
                return f"ndarray[{v.dtype}]{list(v.shape)}"
            if isinstance(v, bytes):
                return f"<{len(v)} bytes>"
            return repr(v)

        items = ", ".join(f"{n}={short(getattr(self, n))}" for n in field_specs(type(self)))
        return f"{type(self).__name__}({items})"

    def encode(self) -> bytes:
        """Returns the msgpack encoding of this message."""
        return encode(self)

    @classmethod
    def decode(cls: type[M], data: bytes) -> M:
        """Decodes ``data`` as this class (any registered class when called on Message)."""
        return decode(data, None if cls is Message else cls)  # type: ignore[return-value]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and np.array_equal(a, b)
        )
    return a == b


def _check_decisions(tokens: np.ndarray, logprobs: np.ndarray) -> None:
    """Checks [N, 5] token rows: slots 0-2 used, unused (-1) slots trailing, their logprob 0."""
    used = tokens >= 0
    bad = np.flatnonzero(~used[:, :3].all(axis=1) | (used[:, 4] & ~used[:, 3]))
    if bad.size:
        raise MessageError(
            "tokens",
            f"expected slots 0-2 >= 0 and unused slots (-1) only at the end, "
            f"got {tokens[bad[0]].tolist()} in row {bad[0]}",
        )
    if (logprobs[~used] != 0).any():
        raise MessageError("logprobs", "expected 0 where the token is -1 (unused slot)")


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class RolloutJob(Message, kind="rollout_job"):
    """Dispatcher -> simulator worker: run some of the G rollouts of one episode seed."""

    job_id: str = id_field()
    iteration: int = int_field(low=0)  # learner iteration the job belongs to
    seed: int = int_field()  # episode seed: scene, start, goal and instruction
    task: str = id_field()  # task name, e.g. "vln", "objnav", "evt"
    scene_id: str = id_field()
    scene_hash: str = id_field()  # the routing key: all G rollouts go to one worker
    group_size: int = int_field(low=1)  # G
    group_indices: tuple[int, ...] = tuple_field(IntSpec(low=0))  # which of G to run
    policy_version: int = int_field(low=0)  # the version the learner expects to be served
    prefix_len: int = int_field(choices=_PREFIX_LEN)  # RVQ levels decoded, L
    sample: bool = bool_field()  # sample tokens (True) or decode greedily

    def _check(self) -> None:
        g = self.group_indices
        if not g or len(set(g)) != len(g) or max(g) >= self.group_size:
            raise MessageError(
                "group_indices",
                f"expected distinct indices in [0, {self.group_size}), got {list(g)[:16]}",
            )


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class RolloutResult(Message, kind="rollout_result"):
    """Simulator worker -> learner: one finished episode, one member of a group.

    Per decision t the worker records the 5 tokens the policy emitted
    (``apos opos act_L0 act_L1 act_L2``; with prefix length L < 3 the unused trailing action
    slots are -1 with log-prob 0), their behaviour log-probs, the policy version that produced
    them, the events, and the observed frame, from which the learner recomputes log-probs.
    Duplicates are recognised by (iteration, seed, group_index). ``frames`` dominates the
    size: 300 decisions of 224x224 RGB are 45 MB, within MAX_ARRAY_BYTES.
    """

    job_id: str = id_field()
    iteration: int = int_field(low=0)
    seed: int = int_field()
    group_index: int = int_field(low=0)  # which of the G rollouts of the seed
    worker_id: str = id_field()
    task: str = id_field()
    scene_hash: str = id_field()
    instruction: str = str_field()
    tokens: np.ndarray = array_field("int32", ("T", 5), low=-1)  # [T, 5] int32 token ids
    logprobs: np.ndarray = array_field("float32", ("T", 5), high=0)  # [T, 5] float32 nats
    policy_versions: np.ndarray = array_field("int64", ("T",), low=0)  # [T] int64
    events: np.ndarray = array_field("uint8", ("T",), high=EVENT_MASK)  # [T] uint8 EVENT_* bits
    frames: np.ndarray = array_field("uint8", ("T", "H", "W", 3))  # [T, H, W, 3] uint8 RGB
    metrics: dict[str, float] = map_field(FloatSpec())  # task metrics: sr, spl, ne (m), ...
    reward: float = float_field()  # terminal reward of the episode, unitless
    reward_terms: dict[str, float] = map_field(FloatSpec())  # the terms that sum to reward
    success: bool = bool_field()

    def _check(self) -> None:
        if self.tokens.shape[0] < 1:
            raise MessageError("tokens.shape", "expected T >= 1 decisions, got 0")
        _check_decisions(self.tokens, self.logprobs)


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class InferenceRequest(Message, kind="inference_request"):
    """Simulator worker -> inference server (query): the next decision of B episodes.

    Only the newest frame of each episode travels; the server caches the history per episode
    id and may drop it for the ids in ``finished_episodes``.
    """

    request_id: str = id_field()
    worker_id: str = id_field()
    episode_ids: tuple[str, ...] = tuple_field(_ID, length="B")  # [B]
    step_index: np.ndarray = array_field("int32", ("B",), low=0)  # [B] int32 decision index
    frames: np.ndarray = array_field("uint8", ("B", "H", "W", 3))  # [B, H, W, 3] uint8 RGB
    instructions: tuple[str, ...] = tuple_field(StrSpec(), length="B")  # [B]; needed at step 0
    prefix_len: int = int_field(choices=_PREFIX_LEN)  # RVQ levels to decode, L
    sample: bool = bool_field()  # sample tokens (True) or decode greedily
    finished_episodes: tuple[str, ...] = tuple_field(_ID)  # ids whose cache may be evicted

    def _check(self) -> None:
        if not self.episode_ids:
            raise MessageError("episode_ids", "expected B >= 1 episodes, got 0")
        if len(set(self.episode_ids)) != len(self.episode_ids):
            raise MessageError("episode_ids", "expected distinct episode ids, got duplicates")
        for i in np.flatnonzero(self.step_index == 0):
            if not self.instructions[i]:
                raise MessageError(f"instructions.{i}", "expected an instruction at step 0, got ''")


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class InferenceReply(Message, kind="inference_reply"):
    """Inference server -> simulator worker: the 5 tokens of each episode of a request.

    Rows follow the request's ``episode_ids``. A failed request gets an error reply with
    empty token arrays (see :meth:`failure`).
    """

    request_id: str = id_field()
    policy_version: int = int_field(low=0)  # version of the weights that produced the tokens
    tokens: np.ndarray = array_field("int32", ("B", 5), low=-1)  # [B, 5] int32 token ids
    logprobs: np.ndarray = array_field("float32", ("B", 5), high=0)  # [B, 5] float32 nats
    error: str = str_field(default="")  # "" on success, else what went wrong

    @classmethod
    def failure(cls, request_id: str, error: str, policy_version: int = 0) -> "InferenceReply":
        """Returns an error reply (empty [0, 5] arrays) for ``request_id``."""
        return cls(
            request_id=request_id,
            policy_version=policy_version,
            tokens=np.zeros((0, 5), np.int32),
            logprobs=np.zeros((0, 5), np.float32),
            error=error,
        )

    @property
    def ok(self) -> bool:
        """True when the reply carries tokens, False for an error reply."""
        return not self.error

    def _check(self) -> None:
        rows = self.tokens.shape[0]
        if self.error and rows:
            raise MessageError("tokens.shape", f"expected 0 rows in an error reply, got {rows}")
        if not self.error and not rows:
            raise MessageError("tokens.shape", "expected B >= 1 rows in a success reply, got 0")
        _check_decisions(self.tokens, self.logprobs)


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class WeightChunk(Message, kind="weight_chunk"):
    """Learner -> inference servers: one chunk of a versioned, signed weights payload.

    ``sha256`` and ``hmac`` are those of the whole payload (see :func:`sign_weights`) and are
    repeated in every chunk; :class:`WeightAssembler` joins and verifies the chunks.
    """

    version: int = int_field(low=0)  # policy version of these weights
    chunk_index: int = int_field(low=0)
    num_chunks: int = int_field(low=1)
    total_bytes: int = int_field(low=0)  # length of the whole payload, bytes
    sha256: str = str_field(pattern=_HEX64)  # hex digest of the whole payload
    hmac: str = str_field(pattern=f"(?:{_HEX64})?")  # hex HMAC-SHA256; "" = unsigned
    data: bytes = bytes_field()

    def _check(self) -> None:
        if self.chunk_index >= self.num_chunks:
            raise MessageError(
                "chunk_index", f"expected < num_chunks {self.num_chunks}, got {self.chunk_index}"
            )
        if len(self.data) > self.total_bytes:
            raise MessageError(
                "data", f"expected at most total_bytes {self.total_bytes}, got {len(self.data)}"
            )


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class StatusRecord(Message, kind="status_record"):
    """Any process -> status topic: a periodic flat record of metrics."""

    role: str = id_field()  # one of the ROLE_* of rl_service.keys
    process_id: str = id_field()
    seq: int = int_field(low=0)  # increases by one per record of the process
    time: float = float_field(low=0)  # unix time, seconds
    metrics: dict[str, bool | int | float | str] = map_field(ScalarSpec())  # flat


# ----------------------------------------------------------------------------- codec


def encode(msg: Message) -> bytes:
    """Returns the msgpack encoding of a message: a map with ``schema``, ``kind``, fields."""
    if not isinstance(msg, Message):
        raise TypeError(f"expected a Message, got {type(msg).__name__}")
    out: dict[str, Any] = {"schema": SCHEMA_VERSION, "kind": msg.KIND}
    for name, spec in field_specs(type(msg)).items():
        out[name] = spec.to_wire(getattr(msg, name))
    return msgpack.packb(out, use_bin_type=True)


@overload
def decode(data: bytes, expected: None = None) -> Message: ...
@overload
def decode(data: bytes, expected: type[M]) -> M: ...
def decode(data: bytes, expected: type[Message] | None = None) -> Message:
    """Decodes and validates a message.

    Args:
        data: The encoded payload.
        expected: The class the payload must be; None accepts any registered kind.

    Returns:
        The message, with writable numpy arrays of its own.

    Raises:
        MessageError: For any input that is not a valid message (of ``expected``); no other
            exception escapes, whatever the bytes.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError("payload", f"expected bytes, got {_got(data)}")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise MessageError("payload", f"expected <= {MAX_PAYLOAD_BYTES} bytes, got {len(data)}")
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_bin_len=MAX_PAYLOAD_BYTES,
            max_str_len=4 * MAX_STR_LEN,
            max_array_len=MAX_ITEMS,
            max_map_len=MAX_ITEMS,
            max_ext_len=0,
        )
    except Exception as e:  # msgpack raises several types for malformed input
        raise MessageError("payload", f"expected msgpack, got undecodable bytes ({e})") from None
    if not isinstance(obj, dict):
        raise MessageError("payload", f"expected a msgpack map, got {_got(obj)}")
    schema = obj.get("schema")
    if type(schema) is not int or schema != SCHEMA_VERSION:
        raise MessageError("schema", f"expected version {SCHEMA_VERSION}, got {_got(schema)}")
    kind = obj.get("kind")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if expected is Message:
        expected = None
    if expected is not None and cls is not expected:
        raise MessageError("kind", f"expected {expected.KIND!r}, got {_got(kind)}")
    if cls is None:
        raise MessageError("kind", f"expected one of {sorted(MESSAGE_TYPES)}, got {_got(kind)}")
    with _owned(cls.__name__):
        specs = field_specs(cls)
        for name in specs:
            if name not in obj:
                raise MessageError(name, "expected this field, got none")
        for key in obj:
            if key not in specs and key not in ("schema", "kind"):
                raise MessageError(str(key)[:64], "expected no such field, got one")
        return cls(**{name: spec.from_wire(obj[name], name) for name, spec in specs.items()})


# ----------------------------------------------------------------------------- weights


def sign_weights(payload: bytes, version: int, key: bytes) -> tuple[str, str]:
    """Returns (sha256 hex of payload, HMAC-SHA256 hex of version + digest under ``key``).

    The HMAC covers ``version.to_bytes(8, "big") + sha256(payload).digest()``, so a payload
    cannot be replayed under another version.
    """
    if not key:
        raise ValueError("expected a non-empty HMAC key, got b''")
    if not 0 <= version <= INT64_MAX:
        raise ValueError(f"expected version in [0, 2**63), got {version}")
    digest = hashlib.sha256(payload).digest()
    mac = hmac.new(key, version.to_bytes(8, "big") + digest, hashlib.sha256)
    return digest.hex(), mac.hexdigest()


def split_weights(
    payload: bytes, version: int, key: bytes, chunk_bytes: int = 4 * 2**20
) -> list[WeightChunk]:
    """Signs ``payload`` and splits it into chunks of at most ``chunk_bytes`` bytes."""
    if chunk_bytes < 1:
        raise ValueError(f"expected chunk_bytes >= 1, got {chunk_bytes}")
    sha, mac = sign_weights(payload, version, key)
    n = max(1, math.ceil(len(payload) / chunk_bytes))
    view = memoryview(payload)
    return [
        WeightChunk(
            version, i, n, len(payload), sha, mac, view[i * chunk_bytes : (i + 1) * chunk_bytes]
        )
        for i in range(n)
    ]


@dataclasses.dataclass
class _Partial:
    """The chunks of one version received so far."""

    head: WeightChunk  # the first chunk received; later ones must agree with it
    chunks: dict[int, bytes]
    received: int = 0  # bytes held in chunks


class WeightAssembler:
    """Joins weight chunks into verified payloads, one version at a time.

    Feed every received chunk to :meth:`add`; it returns the payload when the last chunk of a
    version arrives and the payload's sha256 and HMAC match. Chunks of a version not newer
    than the last completed one are ignored. Versions may interleave; completing one drops
    the older unfinished ones. At most ``max_pending`` versions and ``max_total_bytes`` of
    declared payload are held: an older unfinished version makes room for a newer one,
    never the other way round (such an older chunk is ignored). Not thread-safe: feed it
    from one thread, or under a lock.
    """

    def __init__(self, key: bytes, max_total_bytes: int = 2 * 2**30, max_pending: int = 4):
        """Creates an assembler verifying with the shared HMAC ``key``."""
        if not key:
            raise ValueError("expected a non-empty HMAC key, got b''")
        self._key = key
        self._max_total_bytes = max_total_bytes
        self._max_pending = max_pending
        self._pending: dict[int, _Partial] = {}
        self.version: int | None = None  # the last completed version

    def add(self, chunk: WeightChunk) -> bytes | None:
        """Adds a chunk; returns the verified payload when its version is complete.

        Raises:
            WeightVerificationError: The chunks of a version disagree, or the joined payload
                does not match its sha256 or HMAC; that version is dropped.
            MessageError: A version's ``total_bytes`` exceeds ``max_total_bytes`` (field
                ``total_bytes``).
        """
        v = chunk.version
        if self.version is not None and v <= self.version:
            return None
        part = self._pending.get(v) or self._start(chunk)
        if part is None:
            return None
        for name in ("num_chunks", "total_bytes", "sha256", "hmac"):
            want, got = getattr(part.head, name), getattr(chunk, name)
            if want != got:
                del self._pending[v]
                raise WeightVerificationError(
                    name, f"expected {want!r} as in the other chunks of version {v}, got {got!r}"
                )
        if chunk.chunk_index in part.chunks:
            return None
        part.received += len(chunk.data)
        if part.received > part.head.total_bytes:
            del self._pending[v]
            raise WeightVerificationError(
                "data", f"expected {part.head.total_bytes} bytes in all, got {part.received}"
            )
        part.chunks[chunk.chunk_index] = chunk.data
        if len(part.chunks) < part.head.num_chunks:
            return None
        del self._pending[v]
        payload = b"".join(part.chunks[i] for i in range(part.head.num_chunks))
        self._verify(payload, part.head)
        self.version = v
        self._pending = {k: p for k, p in self._pending.items() if k > v}
        return payload

    def _start(self, chunk: WeightChunk) -> _Partial | None:
        if chunk.total_bytes > self._max_total_bytes:
            raise MessageError(
                "total_bytes",
                f"expected at most {self._max_total_bytes} bytes, got {chunk.total_bytes}",
            )

        def fits() -> bool:
            held = sum(p.head.total_bytes for p in self._pending.values())
            return (
                held + chunk.total_bytes <= self._max_total_bytes
                and len(self._pending) < self._max_pending
            )

        for old in sorted(k for k in self._pending if k < chunk.version):
            if fits():
                break
            del self._pending[old]
        if not fits():
            return None
        part = self._pending[chunk.version] = _Partial(chunk, {})
        return part

    def _verify(self, payload: bytes, head: WeightChunk) -> None:
        if len(payload) != head.total_bytes:
            raise WeightVerificationError(
                "total_bytes", f"expected {head.total_bytes} bytes, got {len(payload)}"
            )
        if not head.hmac:
            raise WeightVerificationError("hmac", "expected signed weights, got no HMAC")
        sha, mac = sign_weights(payload, head.version, self._key)
        if not hmac.compare_digest(sha, head.sha256):
            raise WeightVerificationError("sha256", f"expected {head.sha256}, got {sha}")
        if not hmac.compare_digest(mac, head.hmac):
            raise WeightVerificationError("hmac", "expected an HMAC made with our key, got another")
