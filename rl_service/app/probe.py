"""``navrl probe-grad``: is a GRPO batch big enough for this policy? Measured before a fleet.

The learner's own pieces in one process: an :class:`~inference_server.service.InferenceService`
(requests and replies go through the wire encoding, as over zenoh), the sim worker's
:func:`~sim_worker.worker.run_job` on a resident-scene :class:`MujocoEpisodeSim`, and the
:class:`~learner.grpo.trainer.GRPOTrainer` update with its per-group gradient measurement
(:class:`~learner.grpo.trainer.GradientNoise`). Each iteration draws B fresh seeds with
pairwise-distinct scenes from the chosen pool bins, without replacement as the learner does
(or one fixed draw every iteration), and rolls each out G times. Loss variants (token
weights, decision weights, the stop mask, advantage normalisation) can be scored on the
same rollouts, each with its own gradient measurement: the variant of least noise scale is
the one to train with.

At the default ``lr = 0`` the policy never changes, so the iterations are independent
samples of the SFT policy's gradient: their mean ``grad_signal`` and ``grad_noise`` give the
noise scale (in groups, with jackknife standard errors) that ``learner.grpo.batch_seeds``
should be compared with. With the seeds fixed, the signal measures how far those seeds' own
gradients agree. ``lr > 0`` trains
on the same seeds (an overfitting check: does their reward rise?).

The in-iteration signal is unbiased only for independent groups within an update. Beside
it the summary reports ``cross_iteration``
(:func:`~learner.grpo.noise.cross_noise_scale`): ``|E g|^2`` from the products of the
update gradients of DIFFERENT iterations (independent at lr 0 with fresh seeds), with its
jackknife SE, the noise scale it gives, and ``in_minus_cross`` (in-iteration minus
cross-iteration signal, 0 in expectation without within-update dependence) with its SE.
The Gram matrix of the update gradients (``gram``, per variant) is in the report. Holding
the iterations' gradients costs ``4 x iterations x parameters`` bytes per variant.

Every generator comes from ``seed`` by :mod:`learner.grpo.seeds` (the sampler's draws,
the trainers' subsets and permutations, the in-process inference service's sampling:
the ``rollouts`` stream); the loss variants share the trainer's streams, so they score the
same decision subsets.

Offers:
    probe_gradient.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from learner.grpo.noise import CrossIteration, cross_noise_scale
from learner.grpo.pool import BINS, PoolSampler, group_jobs, load_pool
from learner.grpo.seeds import torch_seed
from learner.grpo.trainer import GRPOTrainer, iteration_metrics, noise_scale
from rl_service.config import NavrlConfig
from rl_service.net.messages import InferenceReply, decode, encode
from rl_service.policy import check_codebook, codebook_hash, load_policy
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import Vocabulary

__all__ = ["probe_gradient"]


def _variant_cfg(cfg: NavrlConfig, overrides: list[str]):
    """``learner.grpo`` with a variant's ``key=value`` overrides (full key paths)."""
    from rl_service.config import load_config

    return load_config(None, [*_as_overrides(cfg), *overrides]).learner.grpo


def _as_overrides(cfg: NavrlConfig) -> list[str]:
    """The run's own learner.grpo settings as overrides, so a variant changes only its keys."""
    import dataclasses
    import json as _json

    return [
        f"learner.grpo.{f.name}={_json.dumps(list(v) if isinstance(v, tuple) else v)}"
        for f in dataclasses.fields(cfg.learner.grpo)
        for v in [getattr(cfg.learner.grpo, f.name)]
    ]


def probe_gradient(
    cfg: NavrlConfig,
    checkpoint: str | Path,
    tokenizer: str | Path,
    pool: str | Path,
    iterations: int = 8,
    bins: tuple[str, ...] = ("mixed",),
    lr: float = 0.0,
    seed: int = 0,
    progress: bool = True,
    fresh: bool = True,
    variants: dict[str, list[str]] | None = None,
) -> dict:
    """Roll out B seeds ``iterations`` times and measure each update's gradient.

    Args:
        cfg: ``learner.grpo`` (B = batch_seeds, G = group_size, decisions_per_episode, the
            loss) and ``inference`` (temperature, prefix_len) as the fleet would use them.
        checkpoint: The policy (also the KL reference).
        tokenizer: Its RVQ tokenizer.
        pool: A ``navrl pool`` file to draw the seeds from.
        iterations: Rollout-and-update rounds.
        bins: Pool bins to draw from.
        lr: Learning rate of the updates (0: measure without changing the policy).
        seed: Seeds the draw and the sampler.
        progress: One line per iteration on stderr.
        fresh: Draw new seeds every iteration, without replacement (as the learner does);
            False rolls out one draw every iteration (how far do those seeds agree?).
        variants: ``name -> ["learner.grpo.KEY=VALUE", ...]``: loss variants scored on the
            same rollouts, each with its own gradient measurement (lr must be 0: the
            variants then see one unchanged policy). The run's own config is ``base``.

    Returns:
        ``{"seeds": [[...] per iteration], "rows": [per-iteration metrics of base],
        "summary": noise_scale(rows) plus B, G, lr, "variants": {name: {"rows", "summary"}}}``.

    Raises:
        ValueError: A negative lr, variants with lr > 0, an unknown bin, or fewer distinct
            scenes in those bins than B.
        CheckpointError: The tokenizer is not the checkpoint's.
    """
    from inference_server.service import InferenceService
    from sim_worker.episode_sim import MujocoEpisodeSim
    from sim_worker.worker import run_job

    if not lr >= 0:
        raise ValueError(f"probe-grad: --lr expected >= 0, got {lr}")
    if variants and lr != 0:
        raise ValueError(f"probe-grad: --variant compares losses at lr 0, got --lr {lr}")
    unknown = [b for b in bins if b not in BINS]
    if unknown:
        raise ValueError(f"probe-grad: unknown bins {unknown}; expected some of {list(BINS)}")
    g = cfg.learner.grpo
    entries = [e for e in load_pool(pool) if e.bin in bins]
    sampler = PoolSampler(entries, {b: 1.0 for b in bins}, seed)
    fixed = None if fresh else sampler.draw(g.batch_seeds)
    policy, reference = load_policy(checkpoint), load_policy(checkpoint)
    tok = RVQTokenizer.load(tokenizer)
    check_codebook(policy, tok, str(checkpoint))
    vocab = Vocabulary.from_config(cfg.tokens)
    temp = cfg.inference.temperature
    service = InferenceService(policy, seed=torch_seed(seed, "rollouts"), temperature=temp)
    losses = {"base": g, **{n: _variant_cfg(cfg, o) for n, o in (variants or {}).items()}}
    trainers = {
        n: GRPOTrainer(policy, reference, c, seed, temp, keep_gradient=True)
        for n, c in losses.items()
    }
    cross = {n: CrossIteration() for n in trainers}
    for trainer in trainers.values():  # the config refuses lr 0; the optimiser takes it
        for group in trainer.opt.param_groups:
            group["lr"] = lr
    sims = [MujocoEpisodeSim(cfg)]
    digest = codebook_hash(reference)

    def infer(request):
        return decode(service.handle([encode(request)])[0], InferenceReply)

    rows: dict[str, list[dict]] = {n: [] for n in trainers}
    drawn = []
    for it in range(iterations):
        t0 = time.perf_counter()
        draw = fixed if fixed is not None else sampler.draw(g.batch_seeds)
        drawn.append([{"task": e.task, "scene_id": e.scene_id, "seed": e.seed} for e in draw])
        results = []
        for job in group_jobs(draw, it, cfg, 0, digest, tag="probe"):
            results += run_job(job, sims, infer, tok, vocab, "probe")
        t1 = time.perf_counter()
        for name, trainer in trainers.items():
            stats = trainer.update(results)
            if trainer.last_gradient is not None:  # None: the update was skipped
                cross[name].add(trainer.last_gradient)
            rows[name].append(
                {
                    "iteration": it + 1,
                    "rollout_s": t1 - t0,
                    "update_s": time.perf_counter() - t1,
                    **iteration_metrics(results),
                    **stats,
                }
            )
        if progress:
            line = " ".join(
                f"{n}: signal {r[-1].get('grad_signal', float('nan')):.4g} "
                f"noise {r[-1].get('grad_noise', float('nan')):.4g}"
                for n, r in rows.items()
            )
            reward = rows["base"][-1]["reward_mean"]
            print(f"probe-grad {it + 1}/{iterations} reward {reward:.3f} {line}", file=sys.stderr)
    shape = {"batch_seeds": g.batch_seeds, "group_size": g.group_size, "lr": lr}
    summaries = {n: _summary(r, cross[n]) for n, r in rows.items()}
    return {
        "seeds": drawn,
        "rows": rows["base"],
        "summary": {**summaries["base"], **shape, "fresh": fresh},
        "gram": cross["base"].gram().tolist(),
        "variants": {
            n: {
                "overrides": (variants or {}).get(n, []),
                "rows": r,
                "summary": summaries[n],
                "gram": cross[n].gram().tolist(),
            }
            for n, r in rows.items()
        },
    }


def _summary(rows: list[dict], cross: CrossIteration) -> dict:
    """:func:`noise_scale` of the rows (in-iteration), ``cross_iteration`` beside it.

    ``cross_iteration`` uses the iterations whose update measured its groups (a row with
    ``grad_signal``, and a gradient kept): the same iterations as the in-iteration estimate
    when no update was skipped.
    """
    gram = cross.gram()
    kept = [r for r in rows if "grad_signal" in r]
    out = noise_scale(rows)
    if len(kept) == len(gram):
        noise = np.array([r["grad_noise"] for r in kept])
        signal = np.array([r["grad_signal"] for r in kept])
        out["cross_iteration"] = cross_noise_scale(gram, noise, signal)
    else:  # an update skipped (no gradient kept) or one of a single group (no in-iteration)
        out["cross_iteration"] = None
    return out
