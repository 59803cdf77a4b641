"""One GRPO update from the rollout results of an iteration.

Groups are the G results of each job (one seed); the terminal reward of an episode is its
advantage source (``advantage_norm``: the paper's std, or mean-centred only; the placebo arm
permutes the advantages within each group). Per episode a capped, event-stratified subset
of decisions is re-scored, each with its inverse-inclusion weight: new log-probs by teacher
forcing from the episode's frames (the same context assembly the inference server used),
reference log-probs under the frozen SFT policy, old log-probs from the rollout. The batch
loss (:func:`learner.grpo.loss.grpo_loss`) is the weighted sum over credited tokens divided by
the batch's credited-token count, so its gradient is that of the paper's token mean over
every decision. A non-finite loss or gradient skips the step. With several learner ranks
(:mod:`learner.distributed`) each scores its share of the groups against the same token
count, so the summed gradient, the step and a skip are those of one rank.

Rollouts served by older weights (``learner.max_staleness`` >= 1) are corrected by
``learner.grpo.off_policy`` (:func:`learner.grpo.loss.behaviour_weights`): the update then
first scores its kept decisions under the proximal policy (the weights before this update,
no gradient; each rank its own groups), clips around it and weights each token by the capped
``pi_prox / pi_behaviour``. With ``none`` (the default at eta = 0) nothing extra is computed.

Each update also measures the signal and the noise of its policy gradient from the
gradients of its groups, weighted as the update weights them
(:class:`learner.grpo.noise.GradientNoise`; :func:`learner.grpo.noise.noise_scale` over
iterations). Both are re-exported here.

Offers:
    GRPOTrainer, GradientNoise, iteration_metrics, behaviour_entropy, noise_scale,
    group_shares, groups_by_job.
"""

from __future__ import annotations

import contextlib
from collections import defaultdict

import numpy as np
import torch

from learner.distributed import Ranks, pack_results, unpack_results
from learner.grpo.loss import (
    TOKEN_GROUPS,
    column_weights,
    group_advantages,
    grpo_loss,
    stratified_decisions,
    token_credit,
)
from learner.grpo.noise import GradientNoise, flat_grad, noise_scale
from learner.grpo.rngstate import restore_rng, rng_state
from learner.grpo.seeds import generator
from rl_service.config.learner import resolve_off_policy
from rl_service.interfaces import PolicyBackend
from rl_service.net.messages import RolloutResult
from rl_service.policy import EpisodeInput, trainable_parameters

__all__ = [
    "GRPOTrainer",
    "GradientNoise",
    "behaviour_entropy",
    "group_shares",
    "groups_by_job",
    "iteration_metrics",
    "noise_scale",
]

_SCALAR_STATS = ("loss", "surrogate", "kl", "clip_fraction", "ratio_mean")  # of GRPOStats
_GROUP_STATS = ("logprob", "kl", "clip_fraction")  # GRPOStats.by_group, per token group
STAT_KEYS = (
    *_SCALAR_STATS,
    *(f"{k}/{g}" for g in TOKEN_GROUPS for k in _GROUP_STATS),
    "share",  # the episodes' summed shares: ~1 with inverse-inclusion weights, not exactly
)
_LOSS_TERMS = ("loss", "surrogate")  # sums over the batch; every other statistic is a mean
# of GRPOStats with an off-policy loss: share-weighted means (the max is reduced apart)
_BEHAVIOUR_STATS = ("behaviour_weight_mean", "behaviour_capped_fraction")


class GRPOTrainer:
    """Owns the optimiser of the policy being trained and the frozen reference.

    Args:
        policy: Trained in place (with LoRA only its adapters train).
        reference: Frozen SFT policy (never updated); None: the policy's own ``reference()``
            (a Hugging Face policy with LoRA: its base with the adapters disabled, no copy).
        grpo: ``learner.grpo`` config (clip_eps, kl_beta, lr, adv_eps, advantage_norm,
            decisions_per_episode, decision_weights, stop_mask, token_weights, placebo,
            epochs, max_grad_norm, off_policy, behaviour_cap).
        seed: The run's seed (``learner.seed``). The stratified subsets draw from its
            ``subsets`` stream (``trainer.rng``), the placebo's permutations from its
            ``placebo`` stream (``trainer.placebo_rng``; :mod:`learner.grpo.seeds`); a
            checkpoint saves both.
        temperature: The inference servers' ``inference.temperature``: new, old and reference
            log-probs are all of the tempered distributions, so the ratio of an unchanged
            policy is 1. Must be > 0: greedy rollouts have no policy gradient.
        ranks: The data-parallel learner ranks (:mod:`learner.distributed`; default one):
            each update scores this rank's share of the groups and sums the gradients.
        max_staleness: ``learner.max_staleness`` (eta, policy versions): resolves
            ``grpo.off_policy: auto`` (:func:`rl_service.config.learner.resolve_off_policy`);
            the resolved variant is ``trainer.off_policy``.
        keep_gradient: Keep each update's (first-epoch, unclipped) gradient as
            ``trainer.last_gradient`` (flat float32; None after a skipped update), for
            :class:`learner.grpo.noise.CrossIteration`. Off: no copy is held between updates.
    """

    def __init__(
        self,
        policy: PolicyBackend,
        reference: PolicyBackend | None,
        grpo,
        seed: int = 0,
        temperature: float = 1.0,
        ranks: Ranks | None = None,
        max_staleness: int = 0,
        keep_gradient: bool = False,
    ) -> None:
        if not temperature > 0:
            raise ValueError(
                f"inference.temperature: expected > 0 for GRPO (0 decodes greedily, and greedy "
                f"rollouts carry no policy gradient), got {temperature}"
            )
        self.policy, self.reference, self.cfg = policy, reference, grpo
        self.temperature = temperature
        if reference is not None:
            for p in reference.model.parameters():
                p.requires_grad_(False)
        self.opt = torch.optim.AdamW(trainable_parameters(policy), lr=grpo.lr, weight_decay=0.0)
        self.rng = generator(seed, "subsets")
        self.placebo_rng = generator(seed, "placebo")
        v = policy.vocab
        self.stop_tokens = (
            v.token("apos", v.reserved("stop")),
            v.token("opos", v.reserved("stop")),
        )
        self.columns = column_weights(grpo.token_weights)  # [5]
        self.ranks = ranks or Ranks()
        self.ranks.check_same(list(policy.model.parameters()))  # every rank loaded the same
        self.off_policy = resolve_off_policy(grpo.off_policy, max_staleness)
        self._stat_keys = STAT_KEYS + (_BEHAVIOUR_STATS if self.off_policy != "none" else ())
        self.keep_gradient = keep_gradient
        self.last_gradient: torch.Tensor | None = None

    def _reference(self):
        """A context manager giving the reference policy (see ``reference`` above)."""
        if self.reference is not None:
            return contextlib.nullcontext(self.reference)
        return self.policy.reference()

    def _inputs(self, pol: PolicyBackend, r: RolloutResult, steps: np.ndarray, grad: bool):
        needed = sorted({s for t in steps for s in pol.needed_steps(int(t))})
        frames = torch.from_numpy(np.ascontiguousarray(r.frames[needed]))
        with torch.set_grad_enabled(grad):
            feats = pol.encode_frames(frames)
        row = {s: feats[k] for k, s in enumerate(needed)}
        return [
            EpisodeInput(r.instruction, {s: row[s] for s in pol.needed_steps(int(t))}, int(t))
            for t in steps
        ]

    def advantages(self, groups: list[list[RolloutResult]]) -> list[np.ndarray]:
        """Each group's advantages (``learner.grpo.advantage_norm``; placebo-permuted)."""
        out = []
        for members in groups:
            r = np.array([[m.reward for m in members]])  # [1, G]
            if self.cfg.advantage_norm == "std":
                a = group_advantages(r, self.cfg.adv_eps)[0]
            else:
                a = (r - r.mean())[0]
            out.append(self.placebo_rng.permutation(a) if self.cfg.placebo else a)
        return out

    @staticmethod
    def _decoded(r: RolloutResult, steps) -> tuple[torch.Tensor, int]:
        """``([n, 5] token ids with -1 as 0, the RVQ prefix width decoded)`` of the steps."""
        tokens = torch.from_numpy(r.tokens[steps].astype(np.int64))  # [n, 5]
        safe = torch.where(tokens >= 0, tokens, torch.zeros_like(tokens))
        return safe, int((tokens >= 0).sum(1).max())

    def _proximal(self, r: RolloutResult, steps) -> torch.Tensor:
        """``[n, 5]`` log-probs of the kept decisions under the weights as they are now.

        Called before the update's first step, so they are the proximal policy's: no
        gradient, the model in eval mode (as the inference server runs it), zeros past the
        decoded width as the other log-probs.
        """
        safe, width = self._decoded(r, steps)
        mode = self.policy.model.training
        self.policy.model.eval()
        try:
            with torch.no_grad():
                ctx = self.policy.context(self._inputs(self.policy, r, steps, False))
                lp = self.policy.logprobs(ctx, safe[:, :width], self.temperature).cpu()
        finally:
            self.policy.model.train(mode)
        if width < 5:
            lp = torch.cat([lp, torch.zeros(len(steps), 5 - width)], 1)
        return lp  # [n, 5]

    def _episode_loss(self, r: RolloutResult, steps, w, credit, a: float, norm: float, prox=None):
        """The loss of one episode's kept decisions (its share of the batch's token mean)."""
        mask = torch.from_numpy(credit[steps])  # [n, 5]
        safe, width = self._decoded(r, steps)  # the RVQ prefix length decoded
        ctx = self.policy.context(self._inputs(self.policy, r, steps, grad=True))
        new_lp = self.policy.logprobs(ctx, safe[:, :width], self.temperature).cpu()  # [n, width]
        with torch.no_grad(), self._reference() as ref:
            rctx = ref.context(self._inputs(ref, r, steps, False))
            ref_lp = ref.logprobs(rctx, safe[:, :width], self.temperature).cpu()
        old = torch.from_numpy(r.logprobs[steps][:, :width])
        if width < 5:
            z = torch.zeros(len(steps), 5 - width)
            new_lp, ref_lp, old = (torch.cat([x, z], 1) for x in (new_lp, ref_lp, old))
        return grpo_loss(
            new_lp,
            old,
            ref_lp,
            torch.full((len(steps),), float(a)),
            mask,
            self.cfg.clip_eps,
            self.cfg.kl_beta,
            weights=torch.from_numpy(w),
            token_weights=self.columns,
            normalizer=norm,
            prox_lp=prox,
            off_policy=self.off_policy,
            behaviour_cap=self.cfg.behaviour_cap,
        )

    def update(self, results: list[RolloutResult]) -> dict[str, float]:
        """One update from the iteration's results (grouped by job); returns its statistics.

        Per episode: the kept decisions (:func:`stratified_decisions`) with their weights
        (``decision_weights``), the credited tokens (:func:`token_credit`), and the episode's
        part of the batch loss: the weighted sum over its kept tokens divided by the batch's
        token count (every decision's credited tokens with ``inverse_inclusion``, the kept
        ones' with ``none``), so the gradient is the gradient of the paper's token mean.

        A non-finite loss or gradient skips the step (nothing changes): the result is then
        ``{"update_skipped": 1.0, "skip_reason": ...}``.

        With several ranks, rank 0 first hands ``results`` and its RNG state to the others
        (in :meth:`follow`); every rank draws the same advantages and decision subsets for
        every group, scores its own groups (``ranks.mine``) against the batch's token count,
        and the summed gradients and statistics decide the step (and a skip) on all ranks.

        With an off-policy loss (``trainer.off_policy`` not ``none``) each rank first scores
        its kept decisions under the proximal policy (the weights before this update, kept
        for every epoch), and the result adds ``behaviour_weight_mean`` and
        ``behaviour_capped_fraction`` (share-weighted means, as the other statistics) and
        ``behaviour_weight_max`` (before the cap, the largest over every rank).
        """
        self.last_gradient = None
        if self.ranks.world > 1 and self.ranks.leader:
            self.ranks.share(pack_results(results, self.rng_states()))
        groups = [members for _, members in sorted(groups_by_job(results).items())]
        adv = self.advantages(groups)
        reweight = self.cfg.decision_weights == "inverse_inclusion"
        parts, norm = [], 0.0  # (episode, kept steps, weights, credit, advantage, group)
        for i, members in enumerate(groups):
            for r, a in zip(members, adv[i], strict=True):
                credit = token_credit(r.tokens, self.stop_tokens, self.cfg.stop_mask)  # [T, 5]
                steps, w = stratified_decisions(r.events, self.cfg.decisions_per_episode, self.rng)
                if not reweight:
                    w = np.ones_like(w)
                norm += float(credit.sum() if reweight else credit[steps].sum())
                parts.append((r, steps, w, credit, float(a), i))
        own = set(self.ranks.mine(len(groups)))
        parts = [p for p in parts if p[5] in own]  # this rank's groups, each whole
        prox = [None] * len(parts)  # [n, 5] each: the proximal log-probs, with an off-policy loss
        if self.off_policy != "none":
            prox = [self._proximal(p[0], p[1]) for p in parts]
        weight_max = 0.0  # the largest behaviour weight before the cap (all are > 0)
        self.policy.model.train()
        params = [p for p in self.policy.model.parameters() if p.requires_grad]
        totals: dict[str, float] = defaultdict(float)
        noise = GradientNoise()
        for epoch in range(self.cfg.epochs):
            stats_acc: dict[str, list[float]] = defaultdict(list)  # this epoch's, per episode
            self.opt.zero_grad(set_to_none=True)
            before = None  # the accumulated gradient before the current group (first epoch)
            for n, (r, steps, w, credit, a, i) in enumerate(parts):
                loss, st = self._episode_loss(r, steps, w, credit, a, norm, prox[n])
                loss.backward()
                share = float((w[:, None] * credit[steps]).sum()) / max(norm, 1e-12)
                stats_acc["share"].append(share)
                for k in _SCALAR_STATS:
                    stats_acc[k].append(st.loss if k == "loss" else share * getattr(st, k))
                if self.off_policy != "none":
                    for k in _BEHAVIOUR_STATS:
                        stats_acc[k].append(share * getattr(st, k))
                    weight_max = max(weight_max, st.behaviour_weight_max)
                for g, d in st.by_group.items():
                    for k, v in d.items():
                        stats_acc[f"{k}/{g}"].append(share * v)
                if epoch == 0 and (n == len(parts) - 1 or parts[n + 1][5] != i):
                    now = flat_grad(params)
                    own = now if before is None else now - before  # group i's part of the update
                    noise.add(own * len(groups))  # the update's gradient is the mean of these
                    before = now
            self.ranks.all_reduce_grads(params)
            if epoch == 0 and self.ranks.world > 1:  # every rank's groups: S is n x the sum
                n, q = self.ranks.sum([noise.n, noise.q])
                noise.merge(int(n), float(q), flat_grad(params) * len(groups))
            sums = self._sums(stats_acc)
            total_share = sums.pop("share", 0.0)
            for k in sums:  # a mean is normalised by the shares it was weighted with
                if k not in _LOSS_TERMS:
                    sums[k] /= max(total_share, 1e-12)
            norm_g = torch.nn.utils.clip_grad_norm_(
                self.policy.model.parameters(), self.cfg.max_grad_norm
            )
            if not (np.isfinite(sums["loss"]) and torch.isfinite(norm_g)):  # on every rank
                self.opt.zero_grad(set_to_none=True)  # never step on NaN / inf
                self.policy.model.eval()
                what = "loss" if not np.isfinite(sums["loss"]) else "gradient"
                return {"update_skipped": 1.0, "skip_reason": f"non-finite {what}"}
            self.opt.step()
            self.ranks.check_same(params)
            for k, v in sums.items():
                totals[k] += v
        self.policy.model.eval()
        n_ep = self.cfg.epochs
        out = {k: v / n_ep for k, v in totals.items()}
        out.update(noise.result())
        if self.keep_gradient:
            self.last_gradient = noise.mean()
        out.update(group_shares(groups))
        if self.off_policy != "none":
            out["behaviour_weight_max"] = self._max(weight_max)
        return out

    def rng_states(self) -> dict[str, dict]:
        """The whole states of the trainer's generators: ``{"subsets": ..., "placebo": ...}``."""
        return {"subsets": rng_state(self.rng), "placebo": rng_state(self.placebo_rng)}

    def set_rng_states(self, states: dict[str, dict]) -> None:
        """Restore :meth:`rng_states` exactly (each checked to read back).

        Raises:
            ValueError: A state is missing or does not restore exactly.
        """
        missing = [k for k in ("subsets", "placebo") if k not in states]
        if missing:
            raise ValueError(f"trainer rng states: expected subsets and placebo, missing {missing}")
        restore_rng(self.rng, states["subsets"], "trainer subsets rng")
        restore_rng(self.placebo_rng, states["placebo"], "trainer placebo rng")

    def _max(self, value: float) -> float:
        """``value``'s maximum over the ranks (a sum of one-hot rows: ``Ranks`` only sums)."""
        if self.ranks.world == 1:
            return value
        row = [0.0] * self.ranks.world
        row[self.ranks.rank] = value
        return float(self.ranks.sum(row).max())

    def follow(self) -> int:
        """Ranks 1..N-1: run rank 0's updates on the rollouts it hands over, until it stops.

        Each update starts from rank 0's generator states (subsets and placebo), so the
        decision subsets and the placebo's permutations are those one rank would draw.
        Returns the updates run.
        """
        done = 0
        while (data := self.ranks.share(None)) is not None:
            results, rng = unpack_results(data)
            self.set_rng_states(rng)
            self.update(results)
            done += 1
        return done

    def _sums(self, acc: dict[str, list[float]]) -> dict[str, float]:
        """One epoch's statistics summed over its episodes, and over the ranks (``STAT_KEYS``)."""
        if self.ranks.world == 1:
            return {k: float(np.sum(v)) for k, v in acc.items()}
        keys = self._stat_keys
        extra = sorted(set(acc) - set(keys))
        if extra:
            raise ValueError(f"GRPO statistics the ranks do not sum: {extra} (add to STAT_KEYS)")
        total = self.ranks.sum([float(np.sum(acc.get(k, []))) for k in keys])
        return dict(zip(keys, total.tolist(), strict=True))


def groups_by_job(results: list[RolloutResult]) -> dict[str, list[RolloutResult]]:
    """``job_id -> its results by group index``, jobs in the order they first appear.

    A job is one seed's group (seed numbers repeat across task families, job ids do not).
    """
    by_job: dict[str, list[RolloutResult]] = defaultdict(list)
    for r in results:
        by_job[r.job_id].append(r)
    return {j: sorted(rs, key=lambda x: x.group_index) for j, rs in by_job.items()}


def group_shares(groups: list[list[RolloutResult]]) -> dict[str, float]:
    """Share of groups whose rewards differ (they carry a gradient) and whose successes do."""
    if not groups:
        return {}
    return {
        "groups_with_variance": float(np.mean([np.ptp([m.reward for m in g]) > 0 for g in groups])),
        "groups_success_mixed": float(
            np.mean([len({bool(m.success) for m in g}) > 1 for g in groups])
        ),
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
        learner.grpo.loss.TOKEN_GROUPS}`` (groups with no emitted token are left out).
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
