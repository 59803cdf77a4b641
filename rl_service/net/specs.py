"""Field specs: what each field of a wire message may hold, checked in Python and on the wire.

A message field declares its spec with a field helper (``int_field(low=0)``,
``array_field("uint8", ("T", "H", "W", 3))``, ...); :func:`field_specs` reads the specs of a
message class back. A spec checks a Python value (normalising it: a list becomes a tuple),
turns it into its msgpack form (``to_wire``: a numpy array as
``{"dtype": "uint8", "shape": [...], "data": <bytes>}``, C order, little-endian) and back
(``from_wire``), and any value that does not match raises :class:`MessageError` naming the
field. A string in an array shape is a named dim, which the message base of
:mod:`rl_service.net.wire` checks across fields.

The field size limits are read from this module when a value is checked, so a test that
lowers one patches it here (``monkeypatch.setattr(specs, "MAX_ARRAY_BYTES", ...)``); the
limit of a whole payload is :data:`rl_service.net.wire.MAX_PAYLOAD_BYTES`.

Offers:
    MAX_ARRAY_BYTES, MAX_STR_LEN, MAX_ITEMS: the field size limits; INT64_MIN, INT64_MAX:
        the range of an int field.
    MessageError: the error that any bad message or payload raises.
    IntSpec, FloatSpec, BoolSpec, StrSpec, BytesSpec, ScalarSpec, TupleSpec, MapSpec,
        ArraySpec: the field specs.
    int_field, float_field, bool_field, str_field, bytes_field, tuple_field, map_field,
        array_field, id_field: dataclass fields carrying a spec (ID_SPEC: that of an id);
        field_specs reads them back.
"""

import dataclasses
import math
import re
from typing import Any

import numpy as np

MAX_ARRAY_BYTES = 64 * 2**20  # default limit of one array or bytes field
MAX_STR_LEN = 2**16  # default limit of one str field, in characters
MAX_ITEMS = 2**16  # limit of the entries of one tuple or map field

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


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


def int_field(
    low: int = INT64_MIN,
    high: int = INT64_MAX,
    choices: tuple[int, ...] | None = None,
    default: Any = dataclasses.MISSING,
):
    """A dataclass field holding an int; see :class:`IntSpec`."""
    return _field(IntSpec(low, high, choices), default)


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


ID_SPEC = StrSpec(min_len=1, max_len=256)  # the spec of an id field


def id_field():
    """A dataclass field holding an id: a str of 1..256 characters."""
    return _field(ID_SPEC)


def field_specs(cls: type) -> dict[str, _Spec]:
    """Returns the spec of each field of a message class, in field order."""
    specs = {f.name: f.metadata.get("spec") for f in dataclasses.fields(cls)}
    missing = [name for name, spec in specs.items() if spec is None]
    if missing:
        raise TypeError(f"{cls.__name__}: fields {missing} have no spec (use int_field etc.)")
    return specs  # type: ignore[return-value]
