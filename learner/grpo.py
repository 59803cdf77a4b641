"""GRPO pieces as pure functions (paper: group-relative objective, optimization details).

    A^(g) = (R^(g) - mean_g R) / (std_g R + 1e-6)                      group advantage
    L = -E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)] + beta KL(pi || pi_ref)   token level

Every token of an episode shares its episode's advantage. The KL term uses the per-token
estimator ``exp(ref - lp) - (ref - lp) - 1`` (non-negative, unbiased for KL(pi || pi_ref)
under samples of pi). Decisions kept per episode are chosen by event stratification: first
and last, every event decision and its immediate neighbours, the rest spread uniformly.

Offers:
    group_advantages, stratified_decisions, grpo_loss, GRPOStats.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["GRPOStats", "group_advantages", "grpo_loss", "stratified_decisions"]

TOKEN_GROUPS = {"pointing": (0, 1), "L0": (2,), "L1": (3,), "L2": (4,)}


def group_advantages(rewards: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Standardise rewards within each group: ``[B, G] -> [B, G]``.

    ``std`` is the population standard deviation of the group (``ddof=0``), as the group
    statistics of the paper's eq. grpo-advantage. A group whose rewards are all equal gets
    advantages of exactly 0.
    """
    r = np.asarray(rewards, dtype=np.float64)
    if r.ndim != 2:
        raise ValueError(f"rewards: expected shape [B, G], got {r.shape}")
    if not np.isfinite(r).all():
        raise ValueError("rewards: contain NaN or inf")
    mean = r.mean(axis=1, keepdims=True)
    std = r.std(axis=1, keepdims=True)
    return (r - mean) / (std + eps)


def stratified_decisions(events: np.ndarray, cap: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of the decisions of one episode kept for the update (sorted).

    Priority: the first and last decisions; every decision with an event and its immediate
    neighbours; then the remaining quota spread uniformly over the timeline (evenly spaced
    among the not yet chosen decisions, with a random phase). If the must-keep set alone
    exceeds ``cap``, the first and last are kept and the event decisions are thinned evenly.

    Args:
        events: ``[T]`` event bitmask per decision.
        cap: Most decisions kept (>= 2 unless T < 2).
        rng: For the phase of the uniform spread.
    """
    t = len(events)
    if t <= cap:
        return np.arange(t)
    must = {0, t - 1}
    hits = np.flatnonzero(np.asarray(events) != 0)
    around = sorted({j for i in hits for j in (i - 1, i, i + 1) if 0 <= j < t} - must)
    if len(must) + len(around) > cap:
        room = cap - len(must)
        pick = np.linspace(0, len(around) - 1, room).round().astype(int) if room > 0 else []
        return np.array(sorted(must | {around[i] for i in pick}))
    chosen = must | set(around)
    rest = np.array(sorted(set(range(t)) - chosen))
    quota = cap - len(chosen)
    if quota > 0 and len(rest):
        step = len(rest) / quota
        offsets = (rng.uniform(0, step) + step * np.arange(quota)).astype(int)
        chosen |= set(rest[np.clip(offsets, 0, len(rest) - 1)].tolist())
    return np.array(sorted(chosen))


@dataclass(frozen=True)
class GRPOStats:
    """Diagnostics of one loss evaluation (floats; per token group where named)."""

    loss: float
    surrogate: float
    kl: float
    clip_fraction: float
    ratio_mean: float
    by_group: dict[str, dict[str, float]]


def grpo_loss(
    new_lp: torch.Tensor,
    old_lp: torch.Tensor,
    ref_lp: torch.Tensor,
    advantages: torch.Tensor,
    mask: torch.Tensor,
    clip_eps: float = 0.2,
    kl_beta: float = 0.01,
) -> tuple[torch.Tensor, GRPOStats]:
    """Token-level clipped surrogate with KL to the reference policy.

    Args:
        new_lp: ``[N, 5]`` log-probs under the policy being trained (with gradients).
        old_lp: ``[N, 5]`` behaviour log-probs (from the rollout).
        ref_lp: ``[N, 5]`` log-probs under the frozen SFT reference.
        advantages: ``[N]`` the episode's group advantage, one per decision.
        mask: ``[N, 5]`` 1 for emitted tokens (an RVQ prefix shorter than 3 leaves zeros).
        clip_eps: The clip range (paper 0.2).
        kl_beta: KL coefficient (paper 0.01).

    Returns:
        ``(loss, stats)``; the loss averages over emitted tokens.
    """
    mask = mask.to(new_lp.dtype)
    ratio = torch.exp(new_lp - old_lp)  # [N, 5]
    adv = advantages[:, None].to(new_lp.dtype)  # [N, 1]
    unclipped = ratio * adv
    clipped = torch.clamp(ratio, 1 - clip_eps, 1 + clip_eps) * adv
    surrogate = torch.minimum(unclipped, clipped)  # [N, 5]
    diff = ref_lp - new_lp
    kl = torch.exp(diff) - diff - 1  # [N, 5], >= 0
    per_token = -surrogate + kl_beta * kl
    n = mask.sum().clamp_min(1)
    loss = (per_token * mask).sum() / n
    with torch.no_grad():
        was_clipped = ((ratio - 1).abs() > clip_eps).to(mask.dtype) * mask
        groups = {}
        for name, cols in TOKEN_GROUPS.items():
            m = mask[:, list(cols)]
            k = m.sum().clamp_min(1)
            groups[name] = {
                "logprob": float((new_lp[:, list(cols)] * m).sum() / k),
                "kl": float((kl[:, list(cols)] * m).sum() / k),
                "clip_fraction": float((was_clipped[:, list(cols)]).sum() / k),
            }
        stats = GRPOStats(
            float(loss),
            float((surrogate * mask).sum() / n),
            float((kl * mask).sum() / n),
            float(was_clipped.sum() / n),
            float((ratio * mask).sum() / n),
            groups,
        )
    return loss, stats
