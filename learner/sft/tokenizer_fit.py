"""Fitting the RVQ action tokenizer on collected expert chunks.

Offers:
    fit_tokenizer: fit on the training, non-stop chunks and save (safetensors).
    tokenizer_summary: held-out ADE per code prefix.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from learner.sft.data import ExpertDataset
from rl_service.config import NavrlConfig
from rl_service.tokens.rvq import RVQTokenizer, ade

__all__ = ["fit_tokenizer", "tokenizer_summary"]


def _tokenizer_chunks(ds: ExpertDataset, cfg: NavrlConfig, holdout: float):
    z = ds.z[(ds.stop == 0) & (ds.keep == 1)].astype(np.float64)  # [M, T, 3]
    if z.shape[1] != cfg.rvq.horizon:
        raise ValueError(f"z: expected horizon rvq.horizon={cfg.rvq.horizon}, got {z.shape[1]}")
    perm = np.random.default_rng(cfg.rvq.seed).permutation(len(z))
    n_test = int(round(holdout * len(z)))
    return z[perm[n_test:]], z[perm[:n_test]]


def tokenizer_summary(
    ds: ExpertDataset, tok: RVQTokenizer, cfg: NavrlConfig, holdout: float = 0.1
) -> dict[str, Any]:
    """Mean ADE (m) per code prefix on the held-out non-stop chunks that ``fit_tokenizer`` left.

    Returns:
        ``{"train_chunks", "test_chunks", "codebook_size", "levels", "ade_per_level": [...]}``
        where entry ``L - 1`` is the ADE of decoding the first ``L`` codes.
    """
    train, test = _tokenizer_chunks(ds, cfg, holdout)
    codes = tok.encode(test) if len(test) else np.zeros((0, tok.levels), np.int64)
    per_level = [
        float(ade(test, tok.decode(codes[:, : lvl + 1])).mean()) if len(test) else float("nan")
        for lvl in range(tok.levels)
    ]
    return {
        "train_chunks": len(train),
        "test_chunks": len(test),
        "codebook_size": tok.codebook_size,
        "levels": tok.levels,
        "ade_per_level": per_level,
    }


def fit_tokenizer(
    ds: ExpertDataset,
    cfg: NavrlConfig,
    out_path: str | Path,
    holdout: float = 0.1,
    progress: bool = True,
) -> RVQTokenizer:
    """Fit the RVQ tokenizer on the training, non-stop chunks and save it (safetensors).

    A ``holdout`` share of the chunks (permuted with ``cfg.rvq.seed``) is left out of the
    fit; the ADE of each code prefix on it goes to stderr (see :func:`tokenizer_summary`).

    Args:
        ds: The expert dataset.
        cfg: ``cfg.rvq`` gives levels, codebook size, lam, iterations, refinement, beam, IRLS
            and seed.
        out_path: Where the tokenizer is written.
        holdout: Share of chunks held out for the ADE report.
        progress: Print the fit's stages and the report to stderr.

    Returns:
        The fitted tokenizer (as saved).
    """
    r = cfg.rvq
    train, _ = _tokenizer_chunks(ds, cfg, holdout)
    if len(train) < r.codebook_size:
        raise ValueError(
            f"fit_tokenizer: {len(train)} training chunks, fewer than rvq.codebook_size="
            f"{r.codebook_size}; collect more episodes or lower rvq.codebook_size"
        )
    tok = RVQTokenizer.fit(
        train,
        levels=r.levels,
        codebook_size=r.codebook_size,
        seed=r.seed,
        lam=r.lam,
        iters=r.kmeans_iters,
        refine_rounds=r.refine_rounds,
        irls=r.irls,
        beam=r.beam_width,
        progress=progress,
    )
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tok.save(out_path)
    if progress:
        rep = tokenizer_summary(ds, tok, cfg, holdout)
        levels = " ".join(f"L{i + 1} {v:.4f}" for i, v in enumerate(rep["ade_per_level"]))
        print(
            f"rvq held-out ADE (m, {rep['test_chunks']} chunks): {levels}",
            file=sys.stderr,
            flush=True,
        )
    return tok
