"""Tiny GRPO trainer inputs shared by the trainer tests and their rank programs.

:func:`tiny_policy` is the tiny policy of :func:`tests.fleet.tiny_policy` in eval mode (no
dropout: two builds score alike); :func:`rollouts` samples episodes from a policy with the
trainer's own context assembly, so a trainer scoring them at the same temperature sees a
ratio of 1. Used by tests/test_grpo.py, tests/test_offpolicy.py and tests/offpolicy_ranks.py.

Offers:
    tiny_policy, rollouts.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["rollouts", "tiny_policy"]


def tiny_policy(cfg):
    """The tiny policy of :func:`tests.fleet.tiny_policy` (seed 0) of ``cfg``, in eval mode."""
    from tests.fleet import tiny_policy as _tiny

    policy = _tiny(cfg)
    policy.model.eval()
    return policy


def rollouts(
    policy, temperature: float = 1.0, seeds=(0, 1), g: int = 2, t: int = 3, first: int = 0
):
    """Groups of ``g`` episodes of ``t`` decisions per seed, sampled from ``policy``.

    Random frames (one generator, seed ``first``), the instruction "go", every decision
    sampled at ``temperature`` from the policy's own context of that step; the policy's
    ``policy_version`` on every decision (0 where it has none), reward ``k + seed`` for
    member ``k``.
    """
    from rl_service.net.messages import RolloutResult
    from rl_service.policy import EpisodeInput

    gen = torch.Generator().manual_seed(first)
    version = int(getattr(policy, "policy_version", 0) or 0)
    out = []
    for seed in seeds:
        for k in range(g):
            frames = torch.randint(0, 256, (t, 96, 96, 3), dtype=torch.uint8, generator=gen)
            with torch.no_grad():
                feats = policy.encode_frames(frames)
            inputs = [
                EpisodeInput("go", {s: feats[s] for s in policy.needed_steps(i)}, i)
                for i in range(t)
            ]
            tokens, lp = policy.sample(policy.context(inputs), 5, False, gen, temperature)
            out.append(
                RolloutResult(
                    job_id=f"j{seed}", iteration=0, seed=seed, group_index=k, worker_id="w",
                    task="vln", scene_hash="h", instruction="go",
                    tokens=tokens.numpy().astype(np.int32), logprobs=lp.numpy(),
                    policy_versions=np.full(t, version, np.int64), events=np.zeros(t, np.uint8),
                    frames=frames.numpy(), metrics={}, reward=float(k + seed), reward_terms={},
                    success=False,
                )
            )  # fmt: skip
    return out
