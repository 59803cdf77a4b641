"""``navrl bench rvq``: precision and speed of the RVQ action tokenizer against a flat codebook.

Fits the 3-level x 256 RVQ tokenizer and the single-level K=4096 (VADv2-style) baseline on the
same training chunks with the same machinery, then measures on held-out chunks: ADE (cm) for
every prefix length L = 1, 2, 3 and for the baseline, the final-heading error, and encode and
decode throughput. The paper reports 0.72 cm (3 RVQ tokens) against 2.48 cm (K=4096).
"""

from __future__ import annotations

import platform
import time
from typing import Any

import numpy as np
import torch

from rl_service.config import NavrlConfig
from rl_service.tokens.motion import synthetic_chunks
from rl_service.tokens.rvq import RVQTokenizer, ade, heading_change
from rl_service.tokens.rvq_fit import fit_flat_baseline


def _precision(tok: RVQTokenizer, z: np.ndarray, codes: np.ndarray) -> dict[str, float]:
    recon = tok.decode(codes)
    head = np.abs(heading_change(z) - heading_change(recon))
    err = ade(z, recon)
    return {
        "ade_cm": float(err.mean() * 100),
        "ade_cm_median": float(np.median(err) * 100),
        "ade_cm_p90": float(np.quantile(err, 0.9) * 100),
        "final_heading_err_deg": float(np.degrees(head).mean()),
    }


def _timed(fn: Any, *args: Any) -> tuple[Any, float]:
    start = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - start


def run(cfg: NavrlConfig, train: int = 100_000, test: int = 10_000, seed: int = 0) -> dict:
    """Fit both tokenizers on ``train`` synthetic chunks and report on ``test`` held-out ones.

    Args:
        cfg: Config; its ``rvq`` section sets levels, codebook size, lambda and fit settings.
        train: Training chunks.
        test: Held-out chunks (another seed of the same generator).
        seed: Seed of the training data and of the fits; the test set uses ``seed + 1``.

    Returns:
        A JSON-ready report.
    """
    r = cfg.rvq
    z_train = synthetic_chunks(train, seed=seed, horizon=r.horizon, dt=r.dt)
    z_test = synthetic_chunks(test, seed=seed + 1, horizon=r.horizon, dt=r.dt)
    fit_args = dict(seed=seed, lam=r.lam, iters=r.kmeans_iters, beam=r.beam_width, irls=r.irls)
    rvq, rvq_fit_s = _timed(
        lambda: RVQTokenizer.fit(
            z_train,
            levels=r.levels,
            codebook_size=r.codebook_size,
            refine_rounds=r.refine_rounds,
            progress=True,
            **fit_args,
        )
    )
    flat, flat_fit_s = _timed(
        lambda: fit_flat_baseline(
            z_train, codebook_size=r.baseline_codebook_size, progress=True, **fit_args
        )
    )
    codes, enc_s = _timed(rvq.encode, z_test)
    _, dec_s = _timed(rvq.decode_waypoints, codes)
    flat_codes, flat_enc_s = _timed(flat.encode, z_test)
    prefixes = {f"L{n}": _precision(rvq, z_test, codes[:, :n]) for n in range(1, r.levels + 1)}
    baseline = _precision(flat, z_test, flat_codes)
    full = prefixes[f"L{r.levels}"]
    return {
        "bench": "rvq",
        "data": {
            "kind": "synthetic unicycle chunks",
            "train": train,
            "test": test,
            "horizon": r.horizon,
            "dt_s": r.dt,
            "seed": seed,
        },
        "rvq": {
            "levels": r.levels,
            "codebook_size": r.codebook_size,
            "prefix": prefixes,
            "fit_s": rvq_fit_s,
            "encode_traj_per_s": test / enc_s,
            "decode_traj_per_s": test / dec_s,
            "codebook_hash": rvq.codebook_hash,
        },
        "baseline": {
            "codebook_size": r.baseline_codebook_size,
            **baseline,
            "fit_s": flat_fit_s,
            "encode_traj_per_s": test / flat_enc_s,
        },
        "ratio_ade_rvq_to_baseline": full["ade_cm"] / baseline["ade_cm"],
        "monotone_in_L": all(
            prefixes[f"L{n}"]["ade_cm"] > prefixes[f"L{n + 1}"]["ade_cm"]
            for n in range(1, r.levels)
        ),
        "paper": {"rvq_L3_ade_cm": 0.72, "flat_4096_ade_cm": 2.48, "ratio": 0.72 / 2.48},
        "machine": {
            "cpus": torch.get_num_threads(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
    }
