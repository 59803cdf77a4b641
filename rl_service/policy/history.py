"""Temporally aware visual history compression (paper eqs. history-sampling, history-pooling).

For a frame of age ``dT`` (decision steps before the current one):

    f_s(dT) = f_max exp(-dT / tau_s)                 sampling rate (frames per step)
    s(dT)   = max(1, floor(exp(dT / tau_p)))         grid-pooling stride

Selection walks back from the newest history frame accumulating the rate: the frame of age
``a`` is kept when ``floor(sum_{a'<=a} f_s(a'))`` steps up, so recent frames are kept densely
and old ones sparsely (about ``f_max tau_s`` frames in all). The current view (age 0) is
always kept at stride 1. Kept frames are grid-pooled after the vision encoder; when the
visual tokens exceed the budget the oldest kept frames are dropped.

Offers:
    sampling_rate, pooling_stride, select_history, pooled_size, grid_pool, HistoryPlan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = [
    "HistoryPlan",
    "grid_pool",
    "pooled_size",
    "pooling_stride",
    "sampling_rate",
    "select_history",
]


def sampling_rate(age: float, f_max: float, tau_s: float) -> float:
    """``f_s = f_max exp(-age / tau_s)`` (frames per decision step)."""
    return f_max * math.exp(-age / tau_s)


def pooling_stride(age: float, tau_p: float) -> int:
    """``s = max(1, floor(exp(age / tau_p)))``."""
    return max(1, math.floor(math.exp(age / tau_p)))


def pooled_size(grid: int, stride: int) -> int:
    """Side of a ``grid x grid`` patch grid after pooling with ``stride`` (ceil mode)."""
    return -(-grid // stride)


@dataclass(frozen=True)
class HistoryPlan:
    """Which frames enter the context and how coarsely.

    Attributes:
        ages: Ages (decision steps) of the kept frames, oldest first, ending with 0 (current).
        strides: Pooling stride per kept frame.
        tokens: Visual tokens per kept frame.
    """

    ages: tuple[int, ...]
    strides: tuple[int, ...]
    tokens: tuple[int, ...]

    @property
    def total_tokens(self) -> int:
        """Visual tokens of the whole context."""
        return sum(self.tokens)


def select_history(
    step: int, grid: int, f_max: float, tau_s: float, tau_p: float, max_frames: int, budget: int
) -> HistoryPlan:
    """Plan the history of decision ``step`` (frames exist at steps ``0..step``).

    Args:
        step: Current decision index (0 = first decision of the episode).
        grid: Patch-grid side of one encoded frame.
        f_max: Maximum sampling rate.
        tau_s: Sampling decay (decision steps).
        tau_p: Pooling growth (decision steps).
        max_frames: Most history frames besides the current one.
        budget: Cap on visual tokens; the oldest frames go first.

    Returns:
        The plan (the current frame is always in it).
    """
    ages: list[int] = []
    mass = 0.0
    for age in range(1, step + 1):
        before = math.floor(mass)
        mass += sampling_rate(age, f_max, tau_s)
        if math.floor(mass) > before:
            ages.append(age)
        if len(ages) >= max_frames:
            break
    ages = ages[::-1] + [0]  # oldest first, current last
    strides = [1 if a == 0 else pooling_stride(a, tau_p) for a in ages]
    tokens = [pooled_size(grid, s) ** 2 for s in strides]
    while len(ages) > 1 and sum(tokens) > budget:
        ages, strides, tokens = ages[1:], strides[1:], tokens[1:]
    return HistoryPlan(tuple(ages), tuple(strides), tuple(tokens))


def grid_pool(features: torch.Tensor, grid: int, stride: int) -> torch.Tensor:
    """Average-pool a frame's patch features on its grid.

    Args:
        features: ``[..., grid * grid, D]`` patch features (row-major grid).
        grid: Grid side.
        stride: Pooling stride (kernel = stride, ceil mode, padding ignored in the mean).

    Returns:
        ``[..., pooled_size(grid, stride) ** 2, D]``.
    """
    if stride == 1:
        return features
    lead, d = features.shape[:-2], features.shape[-1]
    x = features.reshape(-1, grid, grid, d).permute(0, 3, 1, 2)  # [N, D, g, g]
    x = F.avg_pool2d(x, stride, stride, ceil_mode=True, count_include_pad=False)
    side = x.shape[-1]
    return x.permute(0, 2, 3, 1).reshape(*lead, side * side, d)
