"""Config schema machinery: frozen dataclass sections validated from their type hints.

A config is a tree of frozen dataclasses deriving from :class:`Section`, each field declared
with :func:`param` (default, unit, doc, bounds) or :func:`section` (a nested section). The
concrete navrl sections live in the other modules of :mod:`rl_service.config` (the root in
the package itself); nothing here knows them.

Types follow the type hints: a bool is never an int, an int is accepted for a float, a list
for a tuple (stored as a tuple), ``Literal[...]`` lists the choices, and a float written
``1e-6`` (a string to PyYAML, which wants ``1.0e-6``) is read as a float.

Validation runs in each section's ``__post_init__``, so it also guards direct construction
and ``dataclasses.replace``; there the key path in an error is relative to the section being
built (``clip_eps: ...``). The loader builds each section inside its parent's
``__post_init__`` and every parent prefixes its field name onto an error from below, so the
loader's messages carry the full path (``learner.grpo.clip_eps: ...``).

Offers:
    ConfigError: every bad key or value; the message names the key path, what was expected
        and what arrived, e.g. ``learner.grpo.clip_eps: expected a float in (0, 1), got 'abc'``.
    param, section: the field helpers; their metadata carries doc, unit and bounds.
    Section: the base of every section, with a ``_check`` hook for cross-field checks;
        require: such a check (``require(self, "d_clip", "<=", "success_radius")``).
    from_dict / to_dict: a root section from plain nested data (unknown keys are errors)
        and back.
    load: a YAML file (or nothing) plus dotted overrides into a root section.
    dump: a section as YAML, optionally with each field's doc and unit as comments.
    describe: (key path, value, unit, doc) rows, one per leaf field.
    NO_VALUE: the doc suffix of a default that is a design choice, not the paper's.
    OPTIONAL_PATH: the ``pattern`` of a path field that may be '' (shared by the sections).
"""

from __future__ import annotations

import difflib
import math
import operator
import re
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import field, fields, is_dataclass
from functools import cache, reduce
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml

S = TypeVar("S")  # a root section class

NO_VALUE = "; the paper gives no value."  # appended to the doc of a default the paper lacks
OPTIONAL_PATH = (r"(\S.*)?", "a path or ''")  # the pattern of a path field where '' = none


class ConfigError(ValueError):
    """A bad config key, value or file; the message starts with the key path.

    Args:
        key: Dotted key path of the offending entry, or "" for file-level errors.
        detail: What was expected and what arrived.
    """

    def __init__(self, key: str, detail: str) -> None:
        self.key, self.detail = key, detail
        super().__init__(f"{key}: {detail}" if key else detail)

    def under(self, prefix: str) -> ConfigError:
        """Return the same error with its key path placed under ``prefix``."""
        return ConfigError(_join(prefix, self.key), self.detail)


def param(
    default: Any,
    unit: str,
    doc: str,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    pattern: tuple[str, str] | None = None,
) -> Any:
    """Declare a config field with its default, unit, doc and bounds.

    Choices come from a ``Literal[...]`` type hint, not from here.

    Args:
        default: The default, the paper's value where the paper gives one.
        unit: Unit of the value: "m", "rad", "deg", "s", "decision steps", "count", "unitless"...
        doc: One-line description, shown by describe and the commented YAML dump.
        ge: Inclusive lower bound (numbers; each element of a tuple).
        gt: Exclusive lower bound.
        le: Inclusive upper bound.
        lt: Exclusive upper bound.
        pattern: (regex, meaning): a string (each string of a tuple) must fully match regex;
            errors name the meaning.

    Returns:
        A ``dataclasses.field`` whose metadata holds doc, unit, lo/hi, lo_open/hi_open, pattern.
    """
    meta = {"unit": unit, "doc": doc, "pattern": pattern}
    meta.update(lo=gt if gt is not None else ge, lo_open=gt is not None)
    meta.update(hi=lt if lt is not None else le, hi_open=lt is not None)
    return field(default=default, metadata=meta)


def section(cls: type, doc: str) -> Any:
    """Declare a field holding a nested section ``cls``, built from its defaults."""
    return field(default_factory=cls, metadata={"unit": "section", "doc": doc})


class Section:
    """Mixin of every section: type, range and cross-field checks when an instance is made."""

    def __post_init__(self) -> None:
        hints = _hints(type(self))
        for f in fields(self):
            try:
                value = _coerce(getattr(self, f.name), hints[f.name], f.metadata)
            except ConfigError as exc:
                raise exc.under(f.name) from None
            object.__setattr__(self, f.name, value)  # frozen: lists become tuples, ints floats
        self._check()

    def _check(self) -> None:
        """Cross-field checks; raise ConfigError with keys relative to this section."""


_OPS = {"<": operator.lt, "<=": operator.le, "==": operator.eq, ">=": operator.ge}


def require(cfg: Any, key: str, op: str, other: str, bound: Any = None) -> None:
    """Raise ConfigError at ``key`` unless ``key op other`` holds (dotted paths into cfg)."""
    value = reduce(getattr, key.split("."), cfg)
    bound = reduce(getattr, other.split("."), cfg) if bound is None else bound
    if not _OPS[op](value, bound):
        raise ConfigError(key, f"expected a value {op} {other} ({bound!r}), got {value!r}")


# --- type-driven coercion ---------------------------------------------------------------------

_BAD = object()
_NAMES = {
    bool: ("a bool", "bools"),
    int: ("an int", "ints"),
    float: ("a float", "floats"),
    str: ("a string", "strings"),
}
_EXP_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")  # PyYAML reads 1e-6 as a string


@cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)


def _join(*parts: str) -> str:
    return ".".join(p for p in parts if p)


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _coerce(value: Any, hint: Any, meta: Mapping[str, Any]) -> Any:
    """Return ``value`` checked against ``hint`` and ``meta``, converted; raise ConfigError."""
    if is_dataclass(hint):
        if value is None or isinstance(value, Mapping):
            return build(hint, value or {})
        if isinstance(value, hint):
            return value
    elif (converted := _convert(value, hint, meta)) is not _BAD:
        return converted
    raise ConfigError("", f"expected {_expected(hint, meta)}, got {_show(value)}")


def _convert(value: Any, hint: Any, meta: Mapping[str, Any]) -> Any:
    if get_origin(hint) is tuple:
        args = get_args(hint)
        if not isinstance(value, (list, tuple)):
            return _BAD
        types = [args[0]] * len(value) if args[1:] == (Ellipsis,) else list(args)
        if len(types) != len(value):
            return _BAD
        items = tuple(_convert(v, t, meta) for v, t in zip(value, types, strict=True))
        return _BAD if any(item is _BAD for item in items) else items
    if get_origin(hint) is Literal:  # bool is no int here either: True == 1
        return value if any(type(value) is type(c) and value == c for c in get_args(hint)) else _BAD
    if hint is float and isinstance(value, str) and _EXP_FLOAT.fullmatch(value.strip()):
        value = float(value)
    if not isinstance(value, hint) and not (hint is float and isinstance(value, int)):
        return _BAD
    if isinstance(value, bool) and hint is not bool:
        return _BAD
    if hint is float:
        value = float(value)
        if not math.isfinite(value):
            return _BAD
    if hint is str and meta.get("pattern") and not re.fullmatch(meta["pattern"][0], value):
        return _BAD
    return _BAD if hint in (int, float) and not _in_range(value, meta) else value


def _in_range(x: float, meta: Mapping[str, Any]) -> bool:
    lo, hi = meta.get("lo"), meta.get("hi")
    above = lo is None or x > lo or (x == lo and not meta["lo_open"])
    below = hi is None or x < hi or (x == hi and not meta["hi_open"])
    return above and below


def _expected(hint: Any, meta: Mapping[str, Any]) -> str:
    if is_dataclass(hint):
        return "a mapping (section)"
    if get_origin(hint) is Literal:
        return "one of " + ", ".join(repr(c) for c in get_args(hint))
    if get_origin(hint) is tuple:
        args = get_args(hint)
        count = "" if args[1:] == (Ellipsis,) else f"{len(args)} "
        what = f"a list of {count}{_NAMES[args[0]][1]}"
    else:
        what = _NAMES[hint][0]
    if meta.get("pattern"):
        return f"{what} ({meta['pattern'][1]})"
    lo, hi = meta.get("lo"), meta.get("hi")
    num = "{:g}".format
    if lo is not None and hi is not None:
        brackets = "(["[not meta["lo_open"]], ")]"[not meta["hi_open"]]
        return f"{what} in {brackets[0]}{num(lo)}, {num(hi)}{brackets[1]}"
    if lo is not None:
        return f"{what} {'>' if meta['lo_open'] else '>='} {num(lo)}"
    if hi is not None:
        return f"{what} {'<' if meta['hi_open'] else '<='} {num(hi)}"
    return what


def build(cls: type, data: Mapping[str, Any]) -> Any:
    """Return ``cls(**data)`` after checking that every key of ``data`` names a field."""
    names = [f.name for f in fields(cls)]
    for key in data:
        if key not in names:
            close = difflib.get_close_matches(str(key), names, n=1)
            hint = f"did you mean {close[0]!r}?" if close else f"expected one of {', '.join(names)}"
            raise ConfigError(str(key), f"unknown key, {hint}")
    return cls(**data)


# --- loading and dumping ----------------------------------------------------------------------


def from_dict(cls: type[S], data: Mapping[str, Any]) -> S:
    """Build a validated root section ``cls`` from plain data (missing keys take defaults).

    Raises:
        ConfigError: On a top level that is not a mapping, an unknown key or a bad value,
            naming its full key path.
    """
    if not isinstance(data, Mapping):
        raise ConfigError("", f"expected a mapping at the top level, got {_show(data)}")
    return build(cls, data)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Return plain nested data (tuples as lists) that from_dict turns back into cfg."""
    return {f.name: _plain(getattr(cfg, f.name)) for f in fields(cfg)}


def _plain(value: Any) -> Any:
    if is_dataclass(value):
        return to_dict(value)
    return list(value) if isinstance(value, tuple) else value


def load(
    cls: type[S],
    path: str | Path | None = None,
    overrides: Mapping[str, Any] | Sequence[str] = (),
) -> S:
    """Load a YAML file into the root section ``cls``, apply dotted-key overrides, validate.

    Args:
        cls: The root section class.
        path: YAML file; None means all defaults. An empty file is all defaults too.
        overrides: Either a mapping ``{"learner.grpo.lr": 2e-6}`` or strings
            ``"learner.grpo.lr=2.0e-6"`` whose value part is read with ``yaml.safe_load``.
            A mapping value given for a section is merged into it.

    Returns:
        The frozen, validated config.

    Raises:
        ConfigError: On a missing or unreadable file, a YAML syntax error, a top level that is
            not a mapping, a malformed override, or any bad key or value.
    """
    data: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError("", f"config file not found: {path}") from None
        except OSError as exc:
            raise ConfigError("", f"cannot read config file {path}: {exc.strerror}") from None
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError("", f"invalid YAML in {path}: {exc}") from None
        if not isinstance(loaded, (dict, type(None))):
            raise ConfigError(
                "", f"{path}: expected a mapping at the top level, got {_show(loaded)}"
            )
        data = loaded or {}
    for key, value in _parse_overrides(overrides):
        *parents, leaf = key.split(".")
        node = data
        for i, part in enumerate(parents):
            if node.get(part) is None:
                node[part] = {}
            if not isinstance(node[part], dict):
                raise ConfigError(
                    _join(*parents[: i + 1]),
                    f"expected a mapping (section), got {_show(node[part])}",
                )
            node = node[part]
        node[leaf] = _merge(node.get(leaf), value)
    return from_dict(cls, data)


def _parse_overrides(overrides: Mapping[str, Any] | Sequence[str]) -> list[tuple[str, Any]]:
    if isinstance(overrides, Mapping):
        return [(str(k), v) for k, v in overrides.items()]
    pairs = []
    for text in [overrides] if isinstance(overrides, str) else overrides:
        key, sep, raw = str(text).partition("=")
        if not sep or not key.strip():
            raise ConfigError("overrides", f"expected 'dotted.key=value', got {_show(text)}")
        try:
            pairs.append((key.strip(), yaml.safe_load(raw)))
        except yaml.YAMLError:
            raise ConfigError(
                key.strip(), f"expected a YAML value after '=', got {raw!r}"
            ) from None
    return pairs


def _merge(old: Any, new: Any) -> Any:
    if isinstance(old, dict) and isinstance(new, Mapping):
        return {**old, **{k: _merge(old.get(k), v) for k, v in new.items()}}
    return new


def dump(cfg: Any, *, comments: bool = False) -> str:
    """Return cfg as YAML that load reads back to an equal config.

    Args:
        cfg: The config to write.
        comments: Put each field's doc above it and its unit after it (the layout of
            ``deploy/configs/default.yaml``).

    Returns:
        The YAML text.
    """
    if not comments:
        return yaml.safe_dump(to_dict(cfg), sort_keys=False)
    return "\n".join(_commented(cfg, 0)) + "\n"


def _commented(obj: Any, depth: int) -> list[str]:
    pad, lines = "  " * depth, []
    for f in fields(obj):
        value, doc = getattr(obj, f.name), f.metadata["doc"]
        if is_dataclass(value):
            lines += [""] if depth == 0 else []
            lines += [f"{pad}{f.name}:  # {doc}", *_commented(value, depth + 1)]
            continue
        lines += textwrap.wrap(
            doc, 96 - len(pad), initial_indent=pad + "# ", subsequent_indent=pad + "# "
        )
        flow = yaml.safe_dump([_plain(value)], default_flow_style=True, width=1 << 20)
        lines.append(f"{pad}{f.name}: {flow.strip()[1:-1]}  # {f.metadata['unit']}")
    return lines


def describe(cfg: Any, prefix: str = "") -> list[tuple[str, Any, str, str]]:
    """Return one (key path, value, unit, doc) row per leaf field, in declaration order.

    Args:
        cfg: A root section or any section below it.
        prefix: Key path of ``cfg`` itself ("" for the root).

    Returns:
        Rows such as ``("learner.grpo.clip_eps", 0.2, "unitless", "Clip range ...")``.
    """
    rows = []
    for f in fields(cfg):
        value, key = getattr(cfg, f.name), _join(prefix, f.name)
        if is_dataclass(value):
            rows += describe(value, key)
        else:
            rows.append((key, value, f.metadata["unit"], f.metadata["doc"]))
    return rows
