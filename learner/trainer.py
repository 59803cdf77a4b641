"""One GRPO update from the rollout results of an iteration.

Groups are the G results of each seed; the terminal reward of an episode is its advantage
source (every token shares it). Per episode a capped, event-stratified subset of decisions
is re-scored: new log-probs by teacher forcing from the episode's frames (the same context
assembly the inference server used), reference log-probs under the frozen SFT policy, old
log-probs from the rollout. Loss: :func:`learner.grpo.grpo_loss`.

Offers:
    GRPOTrainer, iteration_metrics, behaviour_entropy.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import torch

from learner.grpo import TOKEN_GROUPS, group_advantages, grpo_loss, stratified_decisions
from rl_service.messages import RolloutResult
from rl_service.policy import EpisodeInput, TorchPolicy

__all__ = ["GRPOTrainer", "behaviour_entropy", "iteration_metrics"]


class GRPOTrainer:
    """Owns the optimiser of the policy being trained and the frozen reference.

    Args:
        policy: Trained in place.
        reference: Frozen SFT policy (never updated).
        grpo: ``learner.grpo`` config (clip_eps, kl_beta, lr, adv_eps, decisions_per_episode,
            epochs, max_grad_norm).
        seed: Seed of the stratified sampling.
        temperature: The inference servers' ``inference.temperature``: new, old and reference
            log-probs are all of the tempered distributions, so the ratio of an unchanged
            policy is 1. Must be > 0: greedy rollouts have no policy gradient.
    """

    def __init__(
        self,
        policy: TorchPolicy,
        reference: TorchPolicy,
        grpo,
        seed: int = 0,
        temperature: float = 1.0,
    ) -> None:
        if not temperature > 0:
            raise ValueError(
                f"inference.temperature: expected > 0 for GRPO (0 decodes greedily, and greedy "
                f"rollouts carry no policy gradient), got {temperature}"
            )
        self.policy, self.reference, self.cfg = policy, reference, grpo
        self.temperature = temperature
        for p in reference.model.parameters():
            p.requires_grad_(False)
        self.opt = torch.optim.AdamW(policy.model.parameters(), lr=grpo.lr, weight_decay=0.0)
        self.rng = np.random.default_rng(seed)

    def _inputs(self, pol: TorchPolicy, r: RolloutResult, steps: np.ndarray, grad: bool):
        needed = sorted({s for t in steps for s in pol.needed_steps(int(t))})
        frames = torch.from_numpy(np.ascontiguousarray(r.frames[needed]))
        with torch.set_grad_enabled(grad):
            feats = pol.encode_frames(frames)
        row = {s: feats[k] for k, s in enumerate(needed)}
        return [
            EpisodeInput(r.instruction, {s: row[s] for s in pol.needed_steps(int(t))}, int(t))
            for t in steps
        ]

    def update(self, results: list[RolloutResult]) -> dict[str, float]:
        """One update; returns the loss statistics."""
        groups: dict[int, list[RolloutResult]] = defaultdict(list)
        for r in results:
            groups[r.seed].append(r)
        seeds = sorted(groups)
        width = max(len(groups[s]) for s in seeds)
        rewards = np.full((len(seeds), width), np.nan)
        for i, s in enumerate(seeds):
            for j, r in enumerate(sorted(groups[s], key=lambda x: x.group_index)):
                rewards[i, j] = r.reward
        adv = np.zeros_like(rewards)
        for i, s in enumerate(seeds):  # groups may differ in size if G varies; standardise each
            n = len(groups[s])
            adv[i, :n] = group_advantages(rewards[i : i + 1, :n], self.cfg.adv_eps)[0]
        self.policy.model.train()
        stats_acc: dict[str, list[float]] = defaultdict(list)
        for _ in range(self.cfg.epochs):
            self.opt.zero_grad(set_to_none=True)
            total_tokens = 0
            parts = []
            for i, s in enumerate(seeds):
                for j, r in enumerate(sorted(groups[s], key=lambda x: x.group_index)):
                    steps = stratified_decisions(r.events, self.cfg.decisions_per_episode, self.rng)
                    parts.append((r, steps, adv[i, j]))
                    total_tokens += len(steps)
            for r, steps, a in parts:
                tokens = torch.from_numpy(r.tokens[steps].astype(np.int64))  # [n, 5]
                mask = tokens >= 0
                safe = torch.where(mask, tokens, torch.zeros_like(tokens))
                width_used = int(mask.sum(1).max())
                safe, mask_u = safe[:, :width_used], mask[:, :width_used]
                ctx = self.policy.context(self._inputs(self.policy, r, steps, grad=True))
                new_lp = self.policy.logprobs(ctx, safe, self.temperature)
                with torch.no_grad():
                    rctx = self.reference.context(self._inputs(self.reference, r, steps, False))
                    ref_lp = self.reference.logprobs(rctx, safe, self.temperature)
                old = torch.from_numpy(r.logprobs[steps][:, :width_used])
                pad = 5 - width_used
                if pad:
                    z = torch.zeros(len(steps), pad)
                    new_lp, ref_lp, old = (torch.cat([x, z], 1) for x in (new_lp, ref_lp, old))
                    mask_u = torch.cat([mask_u, torch.zeros(len(steps), pad, dtype=torch.bool)], 1)
                loss, st = grpo_loss(
                    new_lp,
                    old,
                    ref_lp,
                    torch.full((len(steps),), float(a)),
                    mask_u,
                    self.cfg.clip_eps,
                    self.cfg.kl_beta,
                )
                (loss * len(steps) / total_tokens).backward()
                w = len(steps) / total_tokens
                for k in ("loss", "surrogate", "kl", "clip_fraction", "ratio_mean"):
                    stats_acc[k].append(w * getattr(st, k))
                for g, d in st.by_group.items():
                    for k, v in d.items():
                        stats_acc[f"{k}/{g}"].append(w * v)
            torch.nn.utils.clip_grad_norm_(self.policy.model.parameters(), self.cfg.max_grad_norm)
            self.opt.step()
        self.policy.model.eval()
        n_ep = self.cfg.epochs
        out = {k: float(np.sum(v)) / n_ep for k, v in stats_acc.items()}
        out["groups_with_variance"] = float(
            np.mean([np.nanstd(rewards[i]) > 0 for i in range(len(seeds))])
        )
        return out


def iteration_metrics(results: list[RolloutResult]) -> dict[str, float]:
    """Per-task reward mean / std and SR, SPL where the task reports it."""
    by_task: dict[str, list[RolloutResult]] = defaultdict(list)
    for r in results:
        by_task[r.task].append(r)
    out: dict[str, float] = {}
    for task, rs in by_task.items():
        rewards = np.array([r.reward for r in rs])
        out[f"reward_mean/{task}"] = float(rewards.mean())
        out[f"reward_std/{task}"] = float(rewards.std())
        out[f"sr/{task}"] = float(np.mean([r.success for r in rs]))
        spl = [r.metrics["spl"] for r in rs if "spl" in r.metrics]
        if spl:
            out[f"spl/{task}"] = float(np.mean(spl))
    out.update(behaviour_entropy(results))
    out["reward_mean"] = float(np.mean([r.reward for r in results]))
    out["sr"] = float(np.mean([r.success for r in results]))
    out["decisions"] = float(sum(len(r.events) for r in results))
    return out


def behaviour_entropy(results: list[RolloutResult]) -> dict[str, float]:
    """Entropy (nats per token) of the policy that sampled the rollouts, per token group.

    ``E_{a ~ pi}[-log pi(a)] = H(pi)``: the mean of ``-log pi(a)`` over the sampled tokens is an
    unbiased estimate of the (family-masked) policy entropy at the visited states, with no
    extra forward pass. With ``inference.temperature != 1`` it is the entropy of the
    sampling distribution; greedy rollouts give 0.

    Returns:
        ``{"entropy": mean over every emitted token, "entropy/<group>": per group of
        learner.grpo.TOKEN_GROUPS}`` (groups with no emitted token are left out).
    """
    lp = np.concatenate([r.logprobs for r in results])  # [D, 5]
    emitted = np.concatenate([r.tokens for r in results]) >= 0  # [D, 5]
    if not emitted.any():
        return {}
    out = {"entropy": float(-lp[emitted].mean())}
    for name, cols in TOKEN_GROUPS.items():
        m = emitted[:, list(cols)]
        if m.any():
            out[f"entropy/{name}"] = float(-lp[:, list(cols)][m].mean())
    return out
