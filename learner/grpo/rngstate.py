"""A numpy generator's whole state, saved and restored exactly (torch-free).

A resumed run must draw what the uninterrupted run draws: the saved state of every generator
(the trainer's subsets and placebo permutations, the pool sampler's draws) is the bit
generator's whole state, including the buffered 32-bit half (``has_uint32``, ``uinteger``)
that a 32-bit draw leaves behind, and a restore is checked to read back exactly.

Offers:
    rng_state, restore_rng.
"""

from __future__ import annotations

from typing import Any

__all__ = ["restore_rng", "rng_state"]

_RNG_KEYS = ("bit_generator", "state", "has_uint32", "uinteger")


def _plain(obj):
    """``obj`` with numpy scalars as Python ones and tuples as lists (JSON as it reads back)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj.item() if hasattr(obj, "item") and not isinstance(obj, int | float) else obj


def rng_state(rng) -> dict[str, Any]:
    """The whole state of a numpy ``Generator`` as JSON-able plain values.

    Every key of ``rng.bit_generator.state``, the buffered 32-bit half (``has_uint32``,
    ``uinteger``) included: without it a resumed run's next 32-bit draw differs.
    """
    state = _plain(rng.bit_generator.state)
    missing = [k for k in _RNG_KEYS if k not in state]
    if missing:
        raise ValueError(f"generator state: expected the keys {_RNG_KEYS}, missing {missing}")
    return state


def restore_rng(rng, saved: dict[str, Any], what: str = "generator") -> None:
    """Sets ``rng`` to a :func:`rng_state` dict, exactly.

    Raises:
        ValueError: ``saved`` lacks a key (a state written without the buffered 32-bit half
            would resume with another next draw), names another bit generator, or the
            generator does not read back as ``saved``.
    """
    missing = [k for k in _RNG_KEYS if k not in saved]
    if missing:
        raise ValueError(f"{what} state: expected the keys {_RNG_KEYS}, missing {missing}")
    rng.bit_generator.state = saved
    back = rng_state(rng)
    if back != _plain(saved):
        raise ValueError(f"{what} state: expected {saved} to restore exactly, read back {back}")
