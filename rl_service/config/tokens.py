"""Configuration sections of the token interface: tokens, RVQ action tokenizer, history.

Offers:
    TokensConfig: the ``tokens`` section (pointing grid, action and timestamp tokens of the
        5-token decision interface).
    RVQConfig: the ``rvq`` section (the residual VQ tokenizer over 10-waypoint SE(2) chunks:
        its shape, distance and fit).
    HistoryConfig: the ``history`` section (temporally aware history compression).

The sections follow the rules of :mod:`rl_service.config` (every field a ``param`` with its
unit, doc and bounds; defaults are the paper's where it gives one).
"""

from __future__ import annotations

from dataclasses import dataclass

from rl_service.config.schema import NO_VALUE as _NO_VALUE
from rl_service.config.schema import Section, param

__all__ = ["HistoryConfig", "RVQConfig", "TokensConfig"]


@dataclass(frozen=True)
class TokensConfig(Section):
    """The 5-token decision interface: pointing grid, action and timestamp tokens."""

    grid_rows: int = param(8, "count", "Pointing-grid rows H_g" + _NO_VALUE, ge=1)  # count
    grid_cols: int = param(8, "count", "Pointing-grid columns W_g" + _NO_VALUE, ge=1)  # count
    codebook_size: int = param(  # count
        256, "count", "Action tokens per RVQ level (paper: 256).", ge=2
    )
    levels: int = param(3, "count", "RVQ action tokens per decision (paper: 3).", ge=1)  # count
    num_timestamps: int = param(  # count
        64, "count", "Timestamp tokens, one per kept history frame.", ge=1
    )


@dataclass(frozen=True)
class RVQConfig(Section):
    """Residual vector-quantised action tokenizer over 10-waypoint SE(2) chunks."""

    horizon: int = param(10, "count", "Waypoints per action chunk (paper: 10).", ge=1)  # count
    levels: int = param(3, "count", "Residual codebooks (paper: 3).", ge=1)  # count
    codebook_size: int = param(256, "count", "Codewords per level (paper: 256).", ge=2)  # count
    lam: float = param(  # m/rad
        0.3, "m/rad", "lambda of d_traj = ADE + lambda |dtheta - dtheta_hat| (paper: 0.3).", ge=0
    )
    kmeans_iters: int = param(  # count
        20, "count", "Lloyd iterations per level of the greedy residual k-means pass.", ge=1
    )
    refine_rounds: int = param(  # count
        4, "count", "Rounds of joint re-encoding and refit of every level; 0 greedy.", ge=0
    )
    beam_width: int = param(  # count
        16, "count", "Beam width of the joint search over levels (fit and encode).", ge=1
    )
    irls: bool = param(  # unitless
        True,
        "unitless",
        "Re-weight the fit towards mean distance (ADE) not mean square.",
    )
    seed: int = param(0, "unitless", "Seed of the k-means initialisation.", ge=0)  # unitless
    dt: float = param(0.2, "s", "Time between consecutive waypoints" + _NO_VALUE, gt=0)  # s
    baseline_codebook_size: int = param(  # count
        4096, "count", "Single-level VADv2-style baseline K (paper: 4096).", ge=2
    )


@dataclass(frozen=True)
class HistoryConfig(Section):
    """Temporally aware history compression (paper eqs. history-sampling, history-pooling).

    The paper gives no numbers for these; the defaults suit the small built-in model.
    """

    f_max: float = param(  # frames per decision step
        1.0, "frames/decision step", "Max sampling rate f_s^max" + _NO_VALUE, gt=0, le=1
    )
    tau_s: float = param(  # decision steps
        8.0, "decision steps", "Decay tau_s of f_s = f_max exp(-dT/tau_s)" + _NO_VALUE, gt=0
    )
    tau_p: float = param(  # decision steps
        2.0, "decision steps", "tau_p of stride max(1, floor(exp(dT/tau_p)))" + _NO_VALUE, gt=0
    )
    max_frames: int = param(  # count
        8, "count", "Most history frames kept besides the current view" + _NO_VALUE, ge=0
    )
    visual_token_budget: int = param(  # tokens
        192, "tokens", "Cap on visual tokens per context (CPU default)" + _NO_VALUE, ge=1
    )
