"""GRPO pieces as pure functions (paper: group-relative objective, optimization details).

    A^(g) = (R^(g) - mean_g R) / (std_g R + 1e-6)                      group advantage
    L = -E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)] + beta KL(pi || pi_ref)   token level

Every credited token of an episode shares its episode's advantage. The KL term uses the
per-token estimator ``exp(ref - lp) - (ref - lp) - 1`` (non-negative, unbiased for
KL(pi || pi_ref) under samples of pi). Decisions kept per episode are chosen by event
stratification: first and last, every event decision and its immediate neighbours, the rest
spread uniformly; each kept decision carries its inverse inclusion probability, so the
capped subset estimates the whole episode without bias (``learner.grpo.decision_weights``).
Where this departs from the paper, a config option keeps the paper's behaviour: the RVQ
tokens of a stop decision carry no credit (``stop_mask``; the simulator ignores them), token
groups can be weighted (``token_weights``), decisions reweighted or not.

Rollouts served by older weights (asynchronous GRPO, ``learner.max_staleness``) are
corrected by ``off_policy`` (see :func:`behaviour_weights`): with a proximal policy pi_prox
(the weights before this update, scored by the learner without gradients), the ratio is
``r = pi / pi_prox`` and each token's clipped surrogate is weighted by a capped behaviour
weight ``pi_prox / pi_behaviour``:

    L = -E[w_b min(r A, clip(r, 1 - eps, 1 + eps) A)] + beta KL(pi || pi_ref)

Offers:
    group_advantages, stratified_decisions, grpo_loss, behaviour_weights, token_credit,
    column_weights, GRPOStats.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = [
    "GRPOStats",
    "behaviour_weights",
    "column_weights",
    "group_advantages",
    "grpo_loss",
    "stratified_decisions",
    "token_credit",
]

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


def stratified_decisions(
    events: np.ndarray, cap: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The decisions of one episode kept for the update, with inverse-inclusion weights.

    Strata, in the paper's priority: the first and last decisions (always kept); every event
    decision with its immediate neighbours (``around``); the rest of the timeline. Within a
    stratum every decision has the same inclusion probability ``P = n_h / N_h``:

    - ``around`` fits the cap with a slot to spare: all of it is kept (P = 1) and the
      remaining quota spreads uniformly over the rest (systematic sampling with a random
      phase: evenly spaced, each decision kept with probability quota / N_rest).
    - Otherwise ``around`` is thinned by a uniform random subset (not a fixed pattern), and
      one slot stays with the rest, so every decision of the episode has a non-zero chance
      to be kept.

    ``sum(w[k] * f(indices[k]))`` is then an unbiased estimate of ``sum_t f(t)`` over the
    whole episode, for any per-decision ``f`` (Horvitz-Thompson).

    Args:
        events: ``[T]`` event bitmask per decision.
        cap: Most decisions kept (>= 4 when T > cap: the two ends, one of each other stratum).
        rng: For the random subsets and the phase of the uniform spread.

    Returns:
        ``(indices, weights)``: ``[n]`` sorted kept decisions and ``[n]`` float64 weights
        ``1 / P(kept)`` (all 1 when ``T <= cap``).

    Raises:
        ValueError: ``cap < 4`` for an episode longer than the cap.
    """
    t = len(events)
    if t <= cap:
        return np.arange(t), np.ones(t)
    if cap < 4:
        raise ValueError(f"cap: expected >= 4 for an episode of {t} decisions, got {cap}")
    ends = {0, t - 1}
    hits = np.flatnonzero(np.asarray(events) != 0)
    around = np.array(
        sorted({j for i in hits for j in (i - 1, i, i + 1) if 0 <= j < t} - ends), dtype=int
    )
    rest = np.array(sorted(set(range(t)) - ends - set(around.tolist())), dtype=int)
    room = cap - len(ends)
    if len(around) + min(1, len(rest)) <= room:
        n_around, n_rest = len(around), min(room - len(around), len(rest))
    else:  # one slot stays with the rest, so none of it has a zero chance
        n_rest = min(1, len(rest))
        n_around = room - n_rest
    kept = [np.array(sorted(ends)), np.sort(rng.choice(around, n_around, replace=False))]
    weights = [np.ones(len(ends)), np.full(n_around, len(around) / max(n_around, 1))]
    if n_rest:
        step = len(rest) / n_rest  # >= 1: each rest decision is hit with probability 1 / step
        offsets = (rng.uniform(0, step) + step * np.arange(n_rest)).astype(int)
        kept.append(rest[offsets])
        weights.append(np.full(n_rest, step))
    idx, w = np.concatenate(kept).astype(int), np.concatenate(weights)
    order = np.argsort(idx)
    return idx[order], w[order]


@dataclass(frozen=True)
class GRPOStats:
    """Diagnostics of one loss evaluation (floats; per token group where named).

    The behaviour weight's (``off_policy`` other than ``none``; 1, 1 and 0 with ``none``):
    ``behaviour_weight_mean`` is the mean weight applied (after the cap: below 1, the
    batch's surrogate is down-weighted), ``behaviour_weight_max`` the largest
    ``pi_prox / pi_behaviour`` before the cap (how far the behaviour policy strayed), and
    ``behaviour_capped_fraction`` the share of tokens above the cap. Means are weighted
    over credited tokens like the other statistics.
    """

    loss: float
    surrogate: float
    kl: float
    clip_fraction: float
    ratio_mean: float
    by_group: dict[str, dict[str, float]]
    behaviour_weight_mean: float = 1.0
    behaviour_weight_max: float = 1.0
    behaviour_capped_fraction: float = 0.0


def behaviour_weights(
    prox_lp: torch.Tensor, old_lp: torch.Tensor, off_policy: str, cap: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The per-token weight of an off-policy-corrected surrogate (no gradient).

    With ``rho_b = pi_prox / pi_behaviour = exp(prox_lp - old_lp)`` and ``C = cap``:

    - ``decoupled``: ``w = rho_b`` where ``rho_b <= C``, else 0 (the token leaves the
      surrogate, not the normaliser). The decoupled PPO objective of AReaL (Fu et al. 2025,
      "AReaL: A Large-Scale Asynchronous Reinforcement Learning System for Language
      Reasoning", eq. 5, after Hilton et al. 2021, "Batch size-invariance for policy
      optimization"), with the cap as AReaL's ``behav_imp_weight_cap`` applies it: tokens
      whose behaviour weight exceeds the cap are filtered out of the loss.
    - ``truncated_is``: ``w = min(rho_b, C)``: the truncated importance sampling of verl
      (``tis_imp_ratio_cap``, verl PR 2953; Yao et al. 2025, "Your Efficient RL Framework
      Secretly Brings You Off-Policy RL Training"): the PPO ratio is taken against the
      policy the learner recomputes (here the proximal one) and the loss of each token is
      multiplied by ``min(pi_old / pi_rollout, C)``, truncated rather than dropped.

    Both are exactly 1 where ``prox_lp == old_lp`` (``exp(0) = 1 <= C``), so with fresh
    rollouts they change nothing.

    Args:
        prox_lp: ``[N, 5]`` log-probs under the proximal policy.
        old_lp: ``[N, 5]`` behaviour log-probs (from the rollout).
        off_policy: ``decoupled`` or ``truncated_is``.
        cap: The cap C (> 1).

    Returns:
        ``(w, rho_b, capped)``: ``[N, 5]`` the weights, the uncapped ratios, and a bool mask
        of the tokens above the cap.
    """
    if off_policy not in ("decoupled", "truncated_is"):
        raise ValueError(f"off_policy: expected 'decoupled' or 'truncated_is', got {off_policy!r}")
    if not cap > 1:
        raise ValueError(f"behaviour_cap: expected > 1, got {cap}")
    with torch.no_grad():
        rho_b = torch.exp(prox_lp - old_lp)  # [N, 5]
        capped = rho_b > cap  # [N, 5]
        if off_policy == "decoupled":
            w = torch.where(capped, torch.zeros_like(rho_b), rho_b)  # [N, 5]
        else:
            w = torch.clamp(rho_b, max=cap)  # [N, 5]
    return w, rho_b, capped


def grpo_loss(
    new_lp: torch.Tensor,
    old_lp: torch.Tensor,
    ref_lp: torch.Tensor,
    advantages: torch.Tensor,
    mask: torch.Tensor,
    clip_eps: float = 0.2,
    kl_beta: float = 0.01,
    weights: torch.Tensor | None = None,
    token_weights: torch.Tensor | None = None,
    normalizer: float | None = None,
    prox_lp: torch.Tensor | None = None,
    off_policy: str = "none",
    behaviour_cap: float = 2.0,
) -> tuple[torch.Tensor, GRPOStats]:
    """Token-level clipped surrogate with KL to the reference policy.

        L = sum_{d, k} w_d m_dk (-c_k s_dk + beta KL_dk) / normalizer

    with the surrogate ``s`` by ``off_policy``:

    - ``none`` (the paper's, and the only one before asynchronous GRPO):
      ``s = min(rho A, clip(rho, 1 - eps, 1 + eps) A)``, ``rho = pi / pi_behaviour``, the
      clip taken around the policy that sampled the rollout.
    - ``decoupled`` and ``truncated_is``:
      ``s = w_b min(r A, clip(r, 1 - eps, 1 + eps) A)``, ``r = pi / pi_prox``, the clip
      taken around the proximal policy and ``w_b`` the capped behaviour weight of
      :func:`behaviour_weights` (detached: its gradient is ``w_b`` times the clipped
      surrogate's). With ``prox_lp == old_lp`` both are ``none`` exactly: ``w_b = 1.0``
      and ``r`` is ``rho`` to the bit.

    Args:
        new_lp: ``[N, 5]`` log-probs under the policy being trained (with gradients).
        old_lp: ``[N, 5]`` behaviour log-probs (from the rollout).
        ref_lp: ``[N, 5]`` log-probs under the frozen SFT reference.
        advantages: ``[N]`` the episode's group advantage, one per decision.
        mask: ``[N, 5]`` 1 for credited tokens (an RVQ prefix shorter than 3, or the RVQ
            tokens of a stop decision, leave zeros): out of the surrogate, ratio and KL.
        clip_eps: The clip range (paper 0.2).
        kl_beta: KL coefficient (paper 0.01).
        weights: ``[N]`` decision weights ``w_d`` (inverse inclusion probabilities of the
            stratified subset); default 1.
        token_weights: ``[5]`` surrogate weight ``c_k`` per token column (the KL keeps
            weight 1); default 1.
        normalizer: The token count the sum is divided by; default ``sum(w_d m_dk)`` (the
            token mean of these decisions). A batch passes the count of credited tokens of
            all its episodes' decisions, kept or not, so that the weighted sum estimates the
            paper's token mean over the whole batch.
        prox_lp: ``[N, 5]`` log-probs under the proximal policy (no gradient); required
            unless ``off_policy`` is ``none`` (where it is not read).
        off_policy: ``decoupled``, ``truncated_is`` or ``none`` (above).
        behaviour_cap: The cap C of the behaviour weight (> 1).

    Returns:
        ``(loss, stats)``; stats are weighted means over credited tokens (``ratio_mean`` and
        ``clip_fraction`` of the ratio that is clipped: ``rho`` or ``r``).
    """
    mask = mask.to(new_lp.dtype)
    w = mask if weights is None else mask * weights[:, None].to(new_lp.dtype)  # [N, 5]
    c = torch.ones(5, dtype=new_lp.dtype) if token_weights is None else token_weights
    if off_policy == "none":
        ratio = torch.exp(new_lp - old_lp)  # [N, 5]
        w_b = rho_b = capped = None
    else:
        if prox_lp is None:
            raise ValueError(f"prox_lp: required with off_policy {off_policy!r}, got None")
        prox_lp = prox_lp.detach().to(new_lp.dtype)
        w_b, rho_b, capped = behaviour_weights(prox_lp, old_lp, off_policy, behaviour_cap)
        ratio = torch.exp(new_lp - prox_lp)  # [N, 5]
    adv = advantages[:, None].to(new_lp.dtype)  # [N, 1]
    unclipped = ratio * adv
    clipped = torch.clamp(ratio, 1 - clip_eps, 1 + clip_eps) * adv
    surrogate = torch.minimum(unclipped, clipped)  # [N, 5]
    if w_b is not None:
        surrogate = w_b * surrogate  # [N, 5]
    diff = ref_lp - new_lp
    kl = torch.exp(diff) - diff - 1  # [N, 5], >= 0
    per_token = -c.to(new_lp.dtype) * surrogate + kl_beta * kl  # [N, 5]
    total = w.sum().clamp_min(1e-12)
    norm = total if normalizer is None else max(float(normalizer), 1e-12)
    loss = (per_token * w).sum() / norm
    with torch.no_grad():
        was_clipped = ((ratio - 1).abs() > clip_eps).to(w.dtype)
        groups = {}
        for name, cols in TOKEN_GROUPS.items():
            m = w[:, list(cols)]
            k = m.sum().clamp_min(1e-12)
            groups[name] = {
                "logprob": float((new_lp[:, list(cols)] * m).sum() / k),
                "kl": float((kl[:, list(cols)] * m).sum() / k),
                "clip_fraction": float((was_clipped[:, list(cols)] * m).sum() / k),
            }
        behaviour = {}
        if w_b is not None:
            credited = w > 0  # [N, 5]
            behaviour = {
                "behaviour_weight_mean": float((w_b * w).sum() / total),
                "behaviour_weight_max": float(rho_b[credited].max()) if credited.any() else 1.0,
                "behaviour_capped_fraction": float((capped.to(w.dtype) * w).sum() / total),
            }
        stats = GRPOStats(
            float(loss),
            float((surrogate * w).sum() / total),
            float((kl * w).sum() / total),
            float((was_clipped * w).sum() / total),
            float((ratio * w).sum() / total),
            groups,
            **behaviour,
        )
    return loss, stats


def token_credit(
    tokens: np.ndarray, stop_tokens: tuple[int, int], stop_mask: bool = True
) -> np.ndarray:
    """Which tokens of each decision carry credit: ``[N, 5]`` token ids -> ``[N, 5]`` bool.

    Emitted tokens (id >= 0) do; with ``stop_mask`` the three RVQ tokens of a stop decision
    (either pointing channel at its reserved stop token, as the sim worker reads it: the
    simulator then ignores the trajectory) do not.

    Args:
        tokens: ``[N, 5]`` decision token ids, -1 where not emitted.
        stop_tokens: The token ids of ``<apos_stop>`` and ``<opos_stop>``.
        stop_mask: Mask a stop decision's RVQ tokens.
    """
    tokens = np.asarray(tokens)
    credit = tokens >= 0  # [N, 5]
    if stop_mask:
        stop = (tokens[:, 0] == stop_tokens[0]) | (tokens[:, 1] == stop_tokens[1])  # [N]
        credit[stop, 2:] = False
    return credit


def column_weights(token_weights) -> torch.Tensor:
    """``(pointing, L0, L1, L2)`` group weights as the ``[5]`` per-column weights."""
    p, l0, l1, l2 = (float(x) for x in token_weights)
    return torch.tensor([p, p, l0, l1, l2])
