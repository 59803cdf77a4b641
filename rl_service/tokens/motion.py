"""Synthetic SE(2) motion chunks for fitting and benchmarking the RVQ action tokenizer.

Until the simulator supplies expert chunks, the tokenizer is fitted and benchmarked on
unicycle motions with varied speed and turn-rate profiles (constant, ramps, sign changes,
smooth waves, stops, in-place turns); optionally a share of holonomic motions with a lateral
component, as a legged base produces (off by default). Each chunk is ``[10, 3]`` per-step
relative motions ``(dx, dy, dtheta)`` in the robot frame at the start of the step: the
representation ``z`` of the paper.

Offers:
    synthetic_chunks: ``n`` chunks, deterministic in ``seed``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["synthetic_chunks"]


def _profile(rng: np.random.Generator, n: int, horizon: int, lo: float, hi: float) -> np.ndarray:
    """Per-step profiles of one scalar: constant, linear ramp, a switch, or a smooth wave.

    Returns:
        ``[n, horizon]`` values in ``[lo, hi]``.
    """
    t = np.linspace(0.0, 1.0, horizon)[None, :]  # [1, T]
    a = rng.uniform(lo, hi, size=(n, 1))
    b = rng.uniform(lo, hi, size=(n, 1))
    kind = rng.integers(0, 4, size=(n, 1))
    switch_at = rng.uniform(0.2, 0.8, size=(n, 1))
    phase = rng.uniform(0.0, 2 * np.pi, size=(n, 1))
    constant = np.broadcast_to(a, (n, horizon))
    ramp = a + (b - a) * t
    switch = np.where(t < switch_at, a, b)
    wave = 0.5 * (a + b) + 0.5 * (b - a) * np.sin(2 * np.pi * t + phase)
    out = np.select([kind == 0, kind == 1, kind == 2], [constant, ramp, switch], wave)
    return np.clip(out, lo, hi)


def synthetic_chunks(
    n: int,
    seed: int = 0,
    horizon: int = 10,
    dt: float = 0.2,  # s per waypoint
    v_max: float = 1.0,  # m/s
    w_max: float = 1.5,  # rad/s
    holonomic_share: float = 0.0,  # fraction with lateral motion (legged bases)
    stop_share: float = 0.05,  # fraction of all-zero (stop) chunks
    turn_share: float = 0.1,  # fraction of in-place turns
) -> np.ndarray:
    """Sample ``n`` SE(2) motion chunks with exact unicycle (arc) integration per step.

    Args:
        n: Number of chunks.
        seed: Seed; the same seed gives the same chunks.
        horizon: Waypoints per chunk.
        dt: Seconds per waypoint.
        v_max: Largest forward speed.
        w_max: Largest turn rate.
        holonomic_share: Share of chunks that also move sideways (up to ``0.5 v_max``).
        stop_share: Share of stop chunks (all zeros).
        turn_share: Share of in-place turns (no translation).

    Returns:
        ``[n, horizon, 3]`` float64 per-step ``(dx, dy, dtheta)`` in the robot frame.
    """
    if n < 0:
        raise ValueError(f"n: expected a count >= 0, got {n}")
    rng = np.random.default_rng(seed)
    v = _profile(rng, n, horizon, 0.0, v_max)  # [N, T] m/s
    w = _profile(rng, n, horizon, -w_max, w_max)  # [N, T] rad/s
    # A straight-ish share: small turn rates are common in navigation.
    straight = rng.random((n, 1)) < 0.3
    w = np.where(straight, w * 0.15, w)
    lateral = np.where(
        rng.random((n, 1)) < holonomic_share,
        _profile(rng, n, horizon, -0.5 * v_max, 0.5 * v_max),
        0.0,
    )  # [N, T] m/s
    kind = rng.random((n, 1))
    turn_only = (kind >= stop_share) & (kind < stop_share + turn_share)
    v = np.where(turn_only, 0.0, v)
    lateral = np.where(turn_only, 0.0, lateral)
    dth = w * dt  # [N, T] rad
    # Exact arc: moving at body velocity (v, lateral) while turning at w for dt.
    small = np.abs(dth) < 1e-9
    safe = np.where(small, 1.0, dth)
    s = np.where(small, 1.0 - dth**2 / 6.0, np.sin(safe) / safe)
    c = np.where(small, dth / 2.0, (1.0 - np.cos(safe)) / safe)
    dx = (v * s - lateral * c) * dt
    dy = (v * c + lateral * s) * dt
    z = np.stack([dx, dy, dth], axis=-1)  # [N, T, 3]
    z[(kind < stop_share)[:, 0]] = 0.0
    return z
