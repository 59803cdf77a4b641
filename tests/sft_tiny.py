"""The tiny SFT inputs shared by tests/test_sft.py and tests/test_eval_harness.py.

:data:`SETS` are the settings of a tiny policy on tiny expert data (:data:`OVERRIDES`: the
same as CLI arguments); :func:`tiny_assets` collects that data, fits its RVQ tokenizer and
makes a checkpoint folder; :func:`one_step_checkpoint` trains one SFT step on it. Each test
module wraps them in module-scoped fixtures of its own.

Offers:
    SETS, OVERRIDES, tiny_assets, one_step_checkpoint.
"""

from __future__ import annotations

import numpy as np

from learner.sft.collect import collect
from learner.sft.data import ExpertDataset
from learner.sft.train import train_sft
from rl_service.config import load_config
from rl_service.tokens.rvq import RVQTokenizer

__all__ = ["OVERRIDES", "SETS", "one_step_checkpoint", "tiny_assets"]

SETS = [
    "learner.sft.train_scenes=2",
    "policy.preset=tiny",
    "rvq.codebook_size=16",
    "tokens.codebook_size=16",
    "learner.sft.batch_size=8",
    "learner.sft.lr=0.003",
    "sim.max_steps=10",
    "rewards.vln.t0=10",
]
OVERRIDES = [x for kv in SETS for x in ("--set", kv)]  # the same, as CLI arguments


def tiny_assets(tmp_path_factory):
    """``(cfg, dataset, tokenizer, checkpoint folder)``: 2 oracle episodes per task family."""
    cfg = load_config(None, SETS)
    data = tmp_path_factory.mktemp("data")
    collect(cfg, data, episodes_per_task=2, progress=False)
    ds = ExpertDataset.load(data)
    tok = RVQTokenizer.fit(ds.z.astype(np.float64), codebook_size=16, iters=3, refine_rounds=0)
    return cfg, ds, tok, tmp_path_factory.mktemp("ckpt")


def one_step_checkpoint(tiny, tmp_path_factory):
    """A checkpoint after one SFT step on the tiny data (its sidecar records tok's hash)."""
    _, ds, tok, _ = tiny
    cfg = load_config(None, [*SETS, "learner.sft.max_steps=1"])
    out = tmp_path_factory.mktemp("one_step") / "p.safetensors"
    return train_sft(cfg, ds, tok, out, progress=False)[1].checkpoint
