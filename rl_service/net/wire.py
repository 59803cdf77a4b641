"""Wire codec: the ``Message`` base class and msgpack encode/decode.

A message is a frozen dataclass subclass of :class:`Message` whose fields each declare a spec
of :mod:`rl_service.net.specs` (``int_field``, ``array_field``, ...); it travels as a msgpack
map ``{"schema": SCHEMA_VERSION, "kind": <kind>, <field>: <value>, ...}``. A numpy array
travels as ``{"dtype": "uint8", "shape": [...], "data": <bytes>}`` (C order, little-endian).
Nothing is ever pickled. The concrete navrl messages live in :mod:`rl_service.net.messages`.

The specs validate a message when it is built, so a bad message can never be sent, and when
it is decoded, where any input that does not match raises :class:`MessageError` naming the
field, and nothing else. A string in an array shape (``("T", "H", "W", 3)``) is a named dim:
all the fields of a message that name the same dim must have the same size along it.

The payload limit is read from this module when a payload is decoded, so a test that lowers
it patches it here (``monkeypatch.setattr(wire, "MAX_PAYLOAD_BYTES", ...)``); the field
limits, also read by :func:`decode`, are those of :mod:`rl_service.net.specs`, patched there.

Offers:
    SCHEMA_VERSION, MAX_PAYLOAD_BYTES: wire version and the size limit of one payload.
    Message: the base class, with ``msg.encode()`` and ``Cls.decode(data)``; MESSAGE_TYPES
        maps each registered ``kind`` to its class.
    encode, decode: message <-> bytes.
    MessageError: re-exported from :mod:`rl_service.net.specs`.
"""

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, ClassVar, TypeVar, overload

import msgpack
import numpy as np

from rl_service.net import specs as _limits  # the field limits, read at decode time
from rl_service.net.specs import ArraySpec, MessageError, TupleSpec, _got, _Spec, field_specs

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "MESSAGE_TYPES",
    "SCHEMA_VERSION",
    "M",
    "Message",
    "MessageError",
    "decode",
    "encode",
]

SCHEMA_VERSION = 3  # 2: RolloutJob.codebook_hash, JobFailure; 3: Announcement, JobFailure.cause,
# WeightChunk.run_id / epoch (and every fleet message in the envelope of rl_service.net.envelope)
MAX_PAYLOAD_BYTES = 256 * 2**20  # limit of one encoded message


# ----------------------------------------------------------------------------- message base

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
            max_str_len=4 * _limits.MAX_STR_LEN,
            max_array_len=_limits.MAX_ITEMS,
            max_map_len=_limits.MAX_ITEMS,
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
