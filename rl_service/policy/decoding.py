"""Constrained decoding's per-position choice, shared by every policy backend.

At decision position ``p`` a backend restricts the next-token distribution to the token
family ``DECISION_FAMILIES[p]`` (the built-in model by an additive mask over its whole
vocabulary, the Hugging Face backend by taking that family's LM-head columns), takes the
log-softmax at the sampling temperature, and picks a token: greedy (argmax), sampled
(``multinomial`` from a generator, or Gumbel-max with keyed noise), or, greedy with a
level-0 cost matrix, the minimum-Bayes-risk L0 code ``argmin_k sum_j p_j C[k, j]``.
Sampling and teacher forcing call the same :func:`family_log_softmax`, so for an unchanged
policy the importance ratio is exactly 1.

Keyed noise is the common random numbers of evaluation: :func:`keyed_gumbel` makes the
Gumbel noise of one token draw a pure function of integers (the evaluation seed, the
episode, the sample index, the decision step and the token position), and the token is
``argmax_i (log p_i + g_i)``, a draw from ``p`` (Gumbel-max). Two policies whose
distributions at a decision are equal draw the same token there, whatever either did at
other decisions or in other episodes; policies that nearly agree mostly draw the same.

Offers:
    decoding_mode, family_log_softmax, family_mask, choose_token, keyed_gumbel.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from rl_service.tokens.vocab import Vocabulary

__all__ = [
    "NEG",
    "choose_token",
    "decoding_mode",
    "family_log_softmax",
    "family_mask",
    "keyed_gumbel",
]

NEG = -1e9  # additive mask value of the tokens outside a position's family


def decoding_mode(greedy: bool, temperature: float) -> tuple[bool, float]:
    """``(greedy, temperature)`` to decode with: temperature 0 means greedy (at 1.0).

    Raises:
        ValueError: A negative (or NaN) temperature.
    """
    if not temperature >= 0:
        raise ValueError(f"temperature: expected >= 0, got {temperature}")
    return greedy or temperature == 0, temperature or 1.0


def family_mask(vocab: Vocabulary) -> torch.Tensor:
    """``[2 + levels, V]`` additive masks: 0 on position ``p``'s family, :data:`NEG` elsewhere."""
    masks = torch.from_numpy(vocab.decision_masks())  # [5, V]
    return torch.where(masks, 0.0, NEG)


def family_log_softmax(
    logits: torch.Tensor, temperature: float = 1.0, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Log-softmax of ``logits / temperature [..., V]`` (float32), under an additive ``mask``.

    Args:
        logits: ``[..., V]`` next-token logits (any float dtype; computed in float32).
        temperature: Divides the logits (1.0: unchanged).
        mask: ``[..., V]`` additive family mask (:func:`family_mask` rows), or None where the
            logits are already only the family's columns.
    """
    logits = logits.float()
    if temperature != 1.0:
        logits = logits / temperature
    return torch.log_softmax(logits if mask is None else logits + mask, dim=-1)


def choose_token(
    lp: torch.Tensor,
    family: str,
    greedy: bool,
    generator: torch.Generator | None = None,
    l0_cost: torch.Tensor | None = None,
    l0_start: int = 0,
    gumbel: torch.Tensor | None = None,
) -> torch.Tensor:
    """The index into ``lp``'s last axis chosen at one decision position, ``[B]`` int64.

    Args:
        lp: ``[B, V]`` log-probs of the position (:func:`family_log_softmax`).
        family: The position's token family (``DECISION_FAMILIES[p]``).
        greedy: Argmax (or MBR on L0) instead of sampling.
        generator: The sampler's random generator.
        l0_cost: ``[K, K]`` distances between the level-0 codewords (greedy only): the L0
            token is then the minimum-Bayes-risk code under the policy's L0 distribution.
        l0_start: Column of the first L0 code in ``lp`` (0 where ``lp`` is the family's).
        gumbel: ``[B, V]`` Gumbel noise (:func:`keyed_gumbel`; sampling only): the token is
            ``argmax(lp + gumbel)`` (in float64) instead of a draw from ``generator``.
    """
    if greedy and l0_cost is not None and family == "act_L0":
        k = l0_cost.shape[0]
        risk = lp[:, l0_start : l0_start + k].exp() @ l0_cost.to(lp).T  # [B, K] expected cost
        return l0_start + risk.argmin(-1)
    if greedy:
        return lp.argmax(-1)
    if gumbel is not None:
        if gumbel.shape != lp.shape:
            raise ValueError(f"gumbel: expected {tuple(lp.shape)}, got {tuple(gumbel.shape)}")
        return (lp.double() + gumbel.to(lp.device, torch.float64)).argmax(-1)
    return torch.multinomial(lp.exp(), 1, generator=generator)[:, 0]


def keyed_gumbel(
    keys: Sequence[Sequence[int]],
    position: int,
    width: int,
    offset: int = 0,
    size: int | None = None,
) -> torch.Tensor:
    """Standard Gumbel noise ``[B, size]``, row ``b`` a function of ``(*keys[b], position)``.

    Each row comes from its own counter-based generator (numpy ``Philox`` keyed by
    ``SeedSequence([*keys[b], position])``), so a draw depends on nothing but its key: not
    on the batch, the order of calls or what was drawn before. Columns ``offset ..
    offset + width - 1`` hold the ``width`` noise values of the family (its index ``i`` in
    column ``offset + i``, so the family's draws do not depend on where the vocabulary puts
    it); the other columns of a wider row are 0 (a masked logit never wins).

    Args:
        keys: One key per row: non-negative integers (e.g. evaluation seed, episode key,
            sample index, decision step).
        position: The decision position (0..4), the last element of every key.
        width: Tokens in the position's family.
        offset: The family's first column.
        size: Columns of a row (default ``offset + width``).

    Raises:
        ValueError: A key element that is not a non-negative integer (the row named).
    """
    size = offset + width if size is None else size
    if offset < 0 or offset + width > size:
        raise ValueError(f"keyed_gumbel: columns {offset}..{offset + width} outside [0, {size})")
    out = np.zeros((len(keys), size))
    for b, key in enumerate(keys):
        ints = [*key, position]
        if not all(isinstance(x, (int, np.integer)) and x >= 0 for x in ints):
            raise ValueError(f"noise key of row {b}: expected non-negative integers, got {ints}")
        gen = np.random.Generator(np.random.Philox(np.random.SeedSequence([int(x) for x in ints])))
        out[b, offset : offset + width] = gen.gumbel(size=width)
    return torch.from_numpy(out)
