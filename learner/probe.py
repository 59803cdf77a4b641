"""``navrl probe-grad``: is a GRPO batch big enough for this policy? Measured before a fleet.

The learner's own pieces in one process: an :class:`~inference_server.service.InferenceService`
(requests and replies go through the wire encoding, as over zenoh), the sim worker's
:func:`~sim_worker.worker.run_job` on a resident-scene :class:`MujocoEpisodeSim`, and the
:class:`~learner.trainer.GRPOTrainer` update with its per-group gradient measurement
(:class:`~learner.trainer.GradientNoise`). One draw of B seeds with pairwise-distinct scenes
from the chosen pool bins is rolled out G times per iteration, every iteration.

At the default ``lr = 0`` the policy never changes, so the iterations are independent
samples of the SFT policy's gradient: their mean ``grad_signal`` and ``grad_noise`` give the
noise scale (in groups) that ``learner.grpo.batch_seeds`` should be compared with. With the
seeds fixed, the signal measures how far those seeds' own gradients agree. ``lr > 0`` trains
on the same seeds (an overfitting check: does their reward rise?).

Offers:
    probe_gradient.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from learner.pool import BINS, group_jobs, load_pool, sample_seeds
from learner.trainer import GRPOTrainer, iteration_metrics, noise_scale
from rl_service.config import NavrlConfig
from rl_service.messages import InferenceReply, decode, encode
from rl_service.policy import check_codebook, codebook_hash, load_policy
from rl_service.rvq import RVQTokenizer
from rl_service.tokens import Vocabulary

__all__ = ["probe_gradient"]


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
) -> dict:
    """Roll out one draw of seeds ``iterations`` times and measure each update's gradient.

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

    Returns:
        ``{"seeds": [...], "rows": [per-iteration metrics], "summary": noise_scale(rows)
        plus B, G, lr}``.

    Raises:
        ValueError: A negative lr, an unknown bin, or fewer distinct scenes in those bins
            than B.
        CheckpointError: The tokenizer is not the checkpoint's.
    """
    from inference_server.service import InferenceService
    from sim_worker.episode_sim import MujocoEpisodeSim
    from sim_worker.worker import run_job

    if not lr >= 0:
        raise ValueError(f"probe-grad: --lr expected >= 0, got {lr}")
    unknown = [b for b in bins if b not in BINS]
    if unknown:
        raise ValueError(f"probe-grad: unknown bins {unknown}; expected some of {list(BINS)}")
    g = cfg.learner.grpo
    entries = [e for e in load_pool(pool) if e.bin in bins]
    rng = np.random.default_rng(seed)
    draw = sample_seeds(entries, g.batch_seeds, {b: 1.0 for b in bins}, rng)
    policy, reference = load_policy(checkpoint), load_policy(checkpoint)
    tok = RVQTokenizer.load(tokenizer)
    check_codebook(policy, tok, str(checkpoint))
    vocab = Vocabulary.from_config(cfg.tokens)
    temp = cfg.inference.temperature
    service = InferenceService(policy, seed=seed, temperature=temp)
    trainer = GRPOTrainer(policy, reference, g, seed, temp)
    for group in trainer.opt.param_groups:  # the config refuses lr 0; the optimiser takes it
        group["lr"] = lr
    sims = [MujocoEpisodeSim(cfg)]
    digest = codebook_hash(reference)

    def infer(request):
        return decode(service.handle([encode(request)])[0], InferenceReply)

    rows = []
    for it in range(iterations):
        t0 = time.perf_counter()
        results = []
        for job in group_jobs(draw, it, cfg, 0, digest, tag="probe"):
            results += run_job(job, sims, infer, tok, vocab, "probe")
        t1 = time.perf_counter()
        stats = trainer.update(results)
        row = {
            "iteration": it + 1,
            "rollout_s": t1 - t0,
            "update_s": time.perf_counter() - t1,
            **iteration_metrics(results),
            **stats,
        }
        rows.append(row)
        if progress:
            snr = row.get("grad_snr", float("nan"))
            print(
                f"probe-grad {it + 1}/{iterations} reward {row['reward_mean']:.3f} "
                f"signal {row.get('grad_signal', float('nan')):.4f} "
                f"noise {row.get('grad_noise', float('nan')):.3f} snr {snr:.3f}",
                file=sys.stderr,
                flush=True,
            )
    return {
        "seeds": [{"task": e.task, "scene_id": e.scene_id, "seed": e.seed} for e in draw],
        "rows": rows,
        "summary": {
            **noise_scale(rows),
            "batch_seeds": g.batch_seeds,
            "group_size": g.group_size,
            "lr": lr,
        },
    }
