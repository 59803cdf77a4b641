"""One GRPO update from the rollout results of an iteration.

Groups are the G results of each seed; the terminal reward of an episode is its advantage
source (every token shares it). Per episode a capped, event-stratified subset of decisions
is re-scored: new log-probs by teacher forcing from the episode's frames (the same context
assembly the inference server used), reference log-probs under the frozen SFT policy, old
log-probs from the rollout. Loss: :func:`learner.grpo.grpo_loss`.

Each update also measures the signal and the noise of its policy gradient from the
gradients of its groups (:class:`GradientNoise`): how many groups per update it takes for
the signal to outweigh the sampling noise.

Offers:
    GRPOTrainer, GradientNoise, iteration_metrics, behaviour_entropy, noise_scale.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import torch

from learner.grpo import TOKEN_GROUPS, group_advantages, grpo_loss, stratified_decisions
from rl_service.messages import RolloutResult
from rl_service.policy import EpisodeInput, TorchPolicy

__all__ = [
    "GRPOTrainer",
    "GradientNoise",
    "behaviour_entropy",
    "iteration_metrics",
    "noise_scale",
]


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
        params = [p for p in self.policy.model.parameters() if p.requires_grad]
        stats_acc: dict[str, list[float]] = defaultdict(list)
        noise = GradientNoise()
        for epoch in range(self.cfg.epochs):
            self.opt.zero_grad(set_to_none=True)
            total_tokens = 0
            parts = []
            group_tokens: dict[int, int] = defaultdict(int)
            for i, s in enumerate(seeds):
                for j, r in enumerate(sorted(groups[s], key=lambda x: x.group_index)):
                    steps = stratified_decisions(r.events, self.cfg.decisions_per_episode, self.rng)
                    parts.append((r, steps, adv[i, j], i))
                    total_tokens += len(steps)
                    group_tokens[i] += len(steps)
            before = None  # the accumulated gradient before the current group (first epoch)
            for n, (r, steps, a, i) in enumerate(parts):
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
                if epoch == 0 and (n == len(parts) - 1 or parts[n + 1][3] != i):
                    now = _flat_grad(params)  # scaled to group i's token-mean gradient
                    own = now if before is None else now - before
                    noise.add(own * (total_tokens / group_tokens[i]))
                    before = now
            torch.nn.utils.clip_grad_norm_(self.policy.model.parameters(), self.cfg.max_grad_norm)
            self.opt.step()
        self.policy.model.eval()
        n_ep = self.cfg.epochs
        out = {k: float(np.sum(v)) / n_ep for k, v in stats_acc.items()}
        out.update(noise.result())
        out["groups_with_variance"] = float(
            np.mean([np.nanstd(rewards[i]) > 0 for i in range(len(seeds))])
        )
        return out


def _flat_grad(params: list[torch.Tensor]) -> torch.Tensor:
    flat = [(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in params]
    return torch.cat(flat).detach().float()


class GradientNoise:
    """Signal and noise of the policy gradient from the gradients of an update's groups.

    Each group (the G rollouts of a seed) gives its own mean gradient ``g_i``: the true
    gradient ``G`` plus noise of covariance ``Sigma`` (the seeds are independent draws, so
    ``Sigma`` holds both the sampling noise of the rollouts and the spread between seeds).
    Over ``n`` groups, with ``S = sum g_i`` and ``Q = sum |g_i|^2``,

        |G|^2    ~ (|S|^2 - Q) / (n (n - 1))      (the mean of g_i . g_j over pairs i != j)
        tr Sigma ~ (Q - |S|^2 / n) / (n - 1)      (the sample variance of the g_i)

    are unbiased. ``tr(Sigma) / |G|^2`` is the gradient noise scale (McCandlish et al. 2018,
    "An Empirical Model of Large-Batch Training"): the number of groups per update at which
    the update's noise is as large as its signal. ``grad_snr = n |G|^2 / tr(Sigma)`` is the
    signal-to-noise ratio of an update of ``n`` groups: well below 1, the step is mostly noise.
    One update's estimate is noisy (``grad_signal`` may be negative); average ``grad_signal``
    and ``grad_noise`` over iterations before taking their ratio (:func:`noise_scale`).
    The learner draws an iteration's seeds without replacement from a finite pool (distinct
    scenes, mostly its N mixed entries), which makes two groups' expected gradients slightly
    anti-correlated: ``grad_signal`` then estimates ``|G|^2 - tr(Sigma_seeds) / (N - 1)``,
    where ``Sigma_seeds`` is the spread of the per-seed expected gradients. A mean signal
    below 0 says the gradient common to the pool is smaller than that spread allows to see.
    Only the running sum and one scalar are kept, whatever ``n``: with the trainer's
    snapshot of the accumulated gradient, the cost is two float32 copies of the gradient.
    """

    def __init__(self) -> None:
        self.n, self.q, self.s = 0, 0.0, None

    def add(self, g: torch.Tensor) -> None:
        """One group's mean gradient (flat)."""
        self.n += 1
        self.q += float(g @ g)
        self.s = g.clone() if self.s is None else self.s + g

    def result(self) -> dict[str, float]:
        """``grad_signal`` (|G|^2), ``grad_noise`` (tr Sigma), ``grad_snr``; {} below 2 groups."""
        if self.n < 2:
            return {}
        n, s2 = self.n, float(self.s @ self.s)
        signal = (s2 - self.q) / (n * (n - 1))
        noise = (self.q - s2 / n) / (n - 1)
        out = {"grad_signal": signal, "grad_noise": noise}
        if noise > 0:  # identical groups have none: no finite ratio to report
            out["grad_snr"] = n * signal / noise
        return out


def noise_scale(rows: list[dict]) -> dict[str, float | int | None]:
    """The gradient noise scale of a run: mean ``grad_noise`` over mean ``grad_signal``.

    ``rows`` are per-iteration metrics (``metrics.jsonl``); rows without the two keys are
    skipped.

    Returns:
        ``iterations`` (rows used), ``signal_mean``, ``noise_mean`` (None without rows) and
        ``groups``: the noise scale in groups, None when the mean signal is not positive
        (the gradient common to the pool is then too small to be seen over this many
        iterations: the noise scale is larger than any value the data could show).
    """
    pairs = [(r["grad_signal"], r["grad_noise"]) for r in rows if "grad_signal" in r]
    if not pairs:
        return {"iterations": 0, "signal_mean": None, "noise_mean": None, "groups": None}
    signal = float(np.mean([p[0] for p in pairs]))
    noise = float(np.mean([p[1] for p in pairs]))
    return {
        "iterations": len(pairs),
        "signal_mean": signal,
        "noise_mean": noise,
        "groups": noise / signal if signal > 0 else None,
    }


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
