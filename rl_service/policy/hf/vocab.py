"""navrl's token families in a Hugging Face tokenizer and model (the added tokens).

The paper's recipe ("Model Architecture"): keep the pretrained VLM and only extend its
vocabulary. :func:`extend_vocabulary` adds ``<t_i>``, ``<apos_i>`` / ``<opos_i>`` (grid cells
then the reserved ``turn``, ``stop``, ``nv``) and the RVQ levels' ``<act_Lk_i>`` to the
tokenizer as new tokens, one contiguous block per family, resizes the embedding and LM-head
rows and initialises the new rows from the existing ones. This changes when the vocabulary
layout does; :mod:`rl_service.policy.hf.backend` (the model wrapper) reads its record.

Offers:
    extend_vocabulary, ADDED_FAMILIES.
"""

from __future__ import annotations

from typing import Any

import torch

from rl_service.tokens.vocab import TokenError, Vocabulary

__all__ = ["ADDED_FAMILIES", "extend_vocabulary"]

ADDED_FAMILIES = ("timestamp", "apos", "opos", "act_L0", "act_L1", "act_L2")


def _added_names(vocab: Vocabulary) -> dict[str, list[str]]:
    """Token strings of each added family, in navrl order (``<apos_12>``, ``<apos_turn>``...)."""
    out = {}
    for family in ADDED_FAMILIES:
        if family not in vocab.offsets:  # fewer RVQ levels
            continue
        start, count = vocab.offsets[family]
        out[family] = [vocab.name(start + i) for i in range(count)]
    return out


def extend_vocabulary(
    model, tokenizer, vocab: Vocabulary, seed: int = 0, noise: float = 0.02
) -> dict[str, Any]:
    """Add navrl's token families to a tokenizer and its model (in place), or check them.

    Each family becomes one contiguous block of new token ids. The input embedding (and an
    untied LM head) grows to cover them; the rows of the new ids are set to the mean of the
    rows of the tokens before them plus Gaussian noise of ``noise`` times those rows' per-column
    standard deviation (seeded), so new tokens start as "an average token" that is not
    exactly degenerate. A tokenizer that already holds all the tokens (a navrl checkpoint) is
    only checked.

    Args:
        model: A ``*ForConditionalGeneration`` model.
        tokenizer: Its tokenizer.
        vocab: The navrl vocabulary layout.
        seed: Seed of the noise.
        noise: Noise scale relative to the existing rows' per-column std.

    Returns:
        The record for the checkpoint sidecar: ``families`` (``family -> [first id, count]``),
        the row counts before and after, and how the new rows were initialised.

    Raises:
        TokenError: Some but not all of the tokens exist, or a family's ids are not
            contiguous.
    """
    names = _added_names(vocab)
    flat = [n for family in names.values() for n in family]
    have = tokenizer.get_vocab()
    present = sum(n in have for n in flat)
    if 0 < present < len(flat):
        raise TokenError(
            f"tokenizer: holds {present} of navrl's {len(flat)} added tokens; expected all or none"
        )
    emb = model.get_input_embeddings()
    rows_before = emb.weight.shape[0]
    record: dict[str, Any] = {"rows_before": rows_before, "added": present == 0}
    if present == 0:
        tokenizer.add_tokens(flat, special_tokens=True)
    families = {}
    for family, fam_names in names.items():
        ids = tokenizer.convert_tokens_to_ids(fam_names)
        if ids != list(range(ids[0], ids[0] + len(ids))):
            raise TokenError(f"tokenizer: the {family} tokens' ids are not contiguous")
        families[family] = [ids[0], len(ids)]
    first = min(f for f, _ in families.values())
    last = max(f + c for f, c in families.values())
    record["families"] = families
    if present:
        if rows_before < last:
            raise TokenError(f"model: {rows_before} embedding rows, the added tokens need {last}")
        record["rows_after"] = rows_before
        return record
    if last > rows_before:  # rows padded to a multiple of 64 (matmul tiles); extras unused
        model.resize_token_embeddings(last, pad_to_multiple_of=64, mean_resizing=False)
    new = torch.arange(first, last)
    gen = torch.Generator().manual_seed(seed)
    weights = [model.get_input_embeddings().weight]
    out = model.get_output_embeddings()
    if out is not None and out.weight is not weights[0]:
        weights.append(out.weight)
    with torch.no_grad():
        for w in weights:
            base = w[:first].float()  # [V_old, d] rows of the tokens before the added ones
            mean, std = base.mean(0), base.std(0)  # [d]
            rand = torch.randn(len(new), w.shape[1], generator=gen)  # [N_new, d]
            w[new] = (mean + noise * std * rand).to(w.device, w.dtype)
    record.update(
        rows_after=model.get_input_embeddings().weight.shape[0],
        init=f"mean of rows [0, {first}) + {noise} * their per-column std * N(0, 1)",
        seed=seed,
        tied=len(weights) == 1,
    )
    return record
