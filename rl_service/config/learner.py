"""Configuration sections of the learner: GRPO, the episode pool, expert data and SFT.

Offers:
    LearnerConfig: the ``learner`` section of :class:`rl_service.config.NavrlConfig`, with
        GRPOConfig (``learner.grpo``), PoolConfig (``learner.pool``) and SFTConfig
        (``learner.sft``), DistributedConfig (``learner.distributed``: data-parallel ranks)
        and the iteration schedule; the metrics trackers (``learner.trackers``, WandbConfig
        ``learner.wandb``); the bounded staleness of asynchronous GRPO
        (``learner.max_staleness``).
    resolve_off_policy: the loss variant ``learner.grpo.off_policy: auto`` stands for.

The sections follow the rules of :mod:`rl_service.config` (every field a ``param`` with its
unit, doc and bounds; defaults are the paper's where it gives one); ``navrl config show``
lists them under ``learner.``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rl_service.config.schema import NO_VALUE as _NO_VALUE
from rl_service.config.schema import ConfigError, Section, param, require, section

OFF_POLICY = ("decoupled", "truncated_is", "none")  # what learner.grpo.off_policy resolves to


def resolve_off_policy(off_policy: str, max_staleness: int) -> str:
    """The loss variant ``learner.grpo.off_policy`` names, with ``auto`` resolved.

    ``auto`` is ``decoupled`` when rollouts may be stale (``max_staleness >= 1``) and
    ``none`` (today's synchronous loss, no proximal forward pass) when they may not.

    Raises:
        ValueError: an unknown variant or a negative staleness.
    """
    if max_staleness < 0:
        raise ValueError(f"learner.max_staleness: expected an int >= 0, got {max_staleness}")
    if off_policy == "auto":
        return "decoupled" if max_staleness >= 1 else "none"
    if off_policy not in OFF_POLICY:
        raise ValueError(
            f"learner.grpo.off_policy: expected 'auto' or one of {list(OFF_POLICY)}, "
            f"got {off_policy!r}"
        )
    return off_policy


@dataclass(frozen=True)
class GRPOConfig(Section):
    """GRPO objective and batch shape (paper section Optimization Details)."""

    group_size: int = param(8, "count", "Rollouts G per episode seed (paper: 8).", ge=2)  # count
    batch_seeds: int = param(  # count
        32, "count", "Seeds B per iteration, distinct scenes (paper: 32).", ge=1
    )
    clip_eps: float = param(  # unitless
        0.2, "unitless", "Clip range epsilon of the surrogate (paper: 0.2).", gt=0, lt=1
    )
    kl_beta: float = param(  # unitless
        0.01, "unitless", "KL weight beta to the frozen SFT policy (paper: 0.01).", ge=0
    )
    lr: float = param(1e-6, "unitless", "Learning rate (paper: 1e-6).", gt=0)  # unitless
    adv_eps: float = param(  # unitless
        1e-6, "unitless", "eps of A = (R - mean) / (std + eps) (paper: 1e-6).", gt=0
    )
    decisions_per_episode: int = param(  # decision steps
        32, "decision steps", "Cap of event-stratified decisions per episode.", ge=2
    )
    epochs: int = param(  # count
        1, "count", "Optimisation passes over each iteration's samples.", ge=1
    )
    max_grad_norm: float = param(  # unitless
        1.0, "unitless", "Gradient-norm clip" + _NO_VALUE, gt=0
    )
    decision_weights: Literal["inverse_inclusion", "none"] = param(  # unitless
        "inverse_inclusion",
        "unitless",
        "Weight of a kept decision in the loss: 'inverse_inclusion' (1 / P(kept), so the"
        " capped subset is an unbiased estimate of the whole episode) or 'none' (the"
        " paper's plain subset: an episode contributes min(T, cap) / T of its score).",
    )
    stop_mask: bool = param(  # unitless
        True,
        "unitless",
        "Mask the RVQ tokens of a stop decision (the simulator ignores them) out of the"
        " surrogate, ratio and KL; False credits all 5 tokens as the paper.",
    )
    token_weights: tuple[float, float, float, float] = param(  # unitless
        (1.0, 1.0, 1.0, 1.0),
        "unitless",
        "Weights of the token groups (pointing, L0, L1, L2) in the surrogate (the KL term"
        " keeps every token); all 1 is the paper's token-level mean.",
        ge=0,
    )
    advantage_norm: Literal["std", "none"] = param(  # unitless
        "std",
        "unitless",
        "A = (R - mean) / (std + eps) ('std', the paper) or R - mean ('none', Dr. GRPO).",
    )
    refill: bool = param(  # unitless
        False,
        "unitless",
        "Dynamic sampling (DAPO): groups whose rewards are all equal are replaced by more"
        " seeds from the pool until the update has batch_seeds informative groups.",
    )
    refill_max_factor: float = param(  # unitless
        3.0,
        "unitless",
        "Refill bound: at most this many times batch_seeds seeds rolled out per iteration.",
        ge=1,
    )
    placebo: bool = param(  # unitless
        False,
        "unitless",
        "Control arm: permute the advantages at random within each group (the same noise"
        " and KL drift as GRPO, no signal). Never for real training.",
    )
    off_policy: Literal["auto", "decoupled", "truncated_is", "none"] = param(  # unitless
        "auto",
        "unitless",
        "Correction of rollouts served by older weights (learner.max_staleness): 'decoupled'"
        " (AReaL: clip around the proximal policy, the weights before this update, and"
        " weight each token by pi_prox / pi_behaviour, tokens above behaviour_cap left"
        " out), 'truncated_is' (the same clip, the weight truncated at behaviour_cap, as"
        " verl's TIS), 'none' (the clip around the behaviour policy, no proximal forward"
        " pass); 'auto' is 'decoupled' when max_staleness >= 1, else 'none'.",
    )
    behaviour_cap: float = param(  # unitless
        2.0,
        "unitless",
        "Cap C of the behaviour weight pi_prox / pi_behaviour (off_policy decoupled or"
        " truncated_is). With clip_eps 0.2 the drift the trust region allows over 2 versions"
        " is (1.2)^2 = 1.44 < 2, so only outliers reach the cap (verl suggests 1.5-5).",
        gt=1,
    )


@dataclass(frozen=True)
class PoolConfig(Section):
    """Difficulty-binned episode pool built with K rollouts of the SFT policy per candidate."""

    candidates: int = param(  # count
        256, "count", "Candidate episodes scored to build the pool.", ge=1
    )
    rollouts_per_candidate: int = param(  # count
        8, "count", "Rollouts K per candidate; successes pick the bin.", ge=2
    )
    share_mixed: float = param(  # unitless
        0.8, "unitless", "Pool share of mixed episodes (they dominate).", ge=0, le=1
    )
    share_always: float = param(  # unitless
        0.1, "unitless", "Pool share of always-solved episodes.", ge=0, le=1
    )
    share_never: float = param(  # unitless
        0.1, "unitless", "Pool share of never-solved episodes.", ge=0, le=1
    )

    def _check(self) -> None:
        total = self.share_mixed + self.share_always + self.share_never
        if abs(total - 1.0) > 1e-6:
            raise ConfigError(
                "", f"expected share_mixed + share_always + share_never == 1, got {total:g}"
            )


@dataclass(frozen=True)
class SFTConfig(Section):
    """Expert data collection, supervised fine-tuning and DAgger (paper: Navigation Data, SFT)."""

    episodes_per_task: int = param(  # count
        300, "count", "Oracle episodes collected per task family" + _NO_VALUE, ge=1
    )
    train_scenes: int = param(40, "count", "Train scenes the episodes spread over.", ge=1)  # count
    stop_cap: float = param(  # unitless
        0.02, "unitless", "Largest share of stop samples in the mixture (paper: 2%).", gt=0, le=1
    )
    cluster_cap: float = param(  # unitless
        0.05, "unitless", "Largest share of one L0 trajectory cluster (paper: 5%).", gt=0, le=1
    )
    batch_size: int = param(32, "count", "Samples per optimiser step.", ge=1)  # count
    pack_len: int = param(  # tokens
        1024, "tokens", "Length of a packed training row (sequence packing).", ge=64
    )
    history_grad: bool = param(  # unitless
        True,
        "unitless",
        "Backpropagate into the vision encoder through history frames too; False encodes"
        " them without gradients (every current view still trains the encoder).",
    )
    lr: float = param(3e-4, "1/step", "AdamW learning rate" + _NO_VALUE, gt=0)  # 1/step
    max_steps: int = param(4000, "count", "Optimiser steps at most.", ge=1)  # count
    time_budget_min: float = param(  # min
        25.0, "min", "Wall-clock budget of one SFT run; stops early when spent.", gt=0
    )
    pointing: bool = param(  # unitless
        True, "unitless", "Supervise the pointing tokens; False is the paper's ablation."
    )
    checkpoint_min: float = param(  # min
        5.0,
        "min",
        "Minutes of training between saves of the resume state (<out>.resume/: weights,"
        " optimiser, sampler); a rerun of the same command resumes from it. 0: never.",
        ge=0,
    )
    stop_prior: Literal["capped", "natural", "expert"] = param(  # unitless
        "natural",
        "unitless",
        "Stop prior of the saved policy: 'capped' keeps the stop logit as trained on the"
        " capped mixture; 'natural' shifts it by the log-odds of the uncapped stop share over"
        " the trained share (logit adjustment), so decoding sees the stop as often as"
        " episodes end; 'expert' takes the uncapped share of the oracle's episodes alone"
        " (DAgger episodes left out; the same as 'natural' on expert data).",
    )
    dagger_rounds: int = param(0, "count", "DAgger rounds after the first SFT.", ge=0)  # count
    dagger_episodes: int = param(  # count
        60, "count", "Policy episodes per task family per DAgger round.", ge=1
    )
    dagger_budget_min: float = param(  # min
        8.0, "min", "Wall-clock budget of the training of one DAgger round.", gt=0
    )
    dagger_lr: float = param(  # 1/step
        3e-4, "1/step", "Peak learning rate of a DAgger round.", gt=0
    )
    dagger_greedy: bool = param(  # unitless
        True, "unitless", "DAgger rollouts decode greedily as evaluation does; False samples."
    )
    seed: int = param(0, "unitless", "Seed of data collection and training.", ge=0)  # unitless


@dataclass(frozen=True)
class DistributedConfig(Section):
    """Data-parallel learner ranks (``navrl learner --nproc N``, ``navrl sft --nproc N``)."""

    nproc: int = param(  # count
        1, "count", "Learner ranks (processes) on this host; --nproc overrides.", ge=1
    )
    backend: Literal["auto", "gloo", "nccl"] = param(  # unitless
        "auto",
        "unitless",
        "torch.distributed backend of the gradient all-reduce: 'auto' is NCCL where CUDA is"
        " available, gloo otherwise (the rollouts always travel over gloo).",
    )
    timeout_s: float = param(  # s
        300.0,
        "s",
        "A collective of an update (gradients, statistics) not complete in this long fails"
        " every rank (a rank that hangs); a rank that dies fails the others at once.",
        gt=0,
    )
    wait_timeout_s: float = param(  # s
        7200.0,
        "s",
        "Longest wait of ranks 1..N-1 for the next iteration's rollouts (or SFT's DAgger"
        " data) while rank 0 collects them; must outlast an iteration's collection.",
        gt=0,
    )


@dataclass(frozen=True)
class WandbConfig(Section):
    """Weights & Biases run of the learner (with ``wandb`` in ``learner.trackers``)."""

    project: str = param("navrl", "unitless", "W&B project of the run.")  # unitless
    entity: str = param(  # unitless
        "", "unitless", "W&B entity (user or team); '' = the logged-in account's default."
    )
    name: str = param(  # unitless
        "", "unitless", "Display name of the W&B run; '' = the run folder's name."
    )
    mode: Literal["online", "offline"] = param(  # unitless
        "online",
        "unitless",
        "'online' streams to the W&B server (needs `wandb login`); 'offline' writes the run"
        " under <run_dir>/wandb for `wandb sync`. WANDB_MODE in the environment wins.",
    )


@dataclass(frozen=True)
class LearnerConfig(Section):
    """Learner: GRPO, the episode pool and the iteration schedule."""

    grpo: GRPOConfig = section(GRPOConfig, "GRPO objective and batch shape.")
    pool: PoolConfig = section(PoolConfig, "Difficulty-binned episode pool.")
    sft: SFTConfig = section(SFTConfig, "Expert data, SFT and DAgger.")
    distributed: DistributedConfig = section(
        DistributedConfig, "Data-parallel learner ranks (torch.distributed)."
    )
    trackers: tuple[str, ...] = param(  # unitless
        ("tensorboard",),
        "unitless",
        "Where each metrics row goes besides metrics.jsonl (step = iteration): 'tensorboard'"
        " (event files in the run folder; the tensorboard package), 'wandb' (learner.wandb;"
        " the wandb package); [] = none.",
        pattern=("tensorboard|wandb", "'tensorboard' or 'wandb'"),
    )
    wandb: WandbConfig = section(WandbConfig, "Weights & Biases run (trackers: [wandb]).")
    iterations: int = param(100, "count", "GRPO iterations to run" + _NO_VALUE, ge=1)  # count
    checkpoint_every: int = param(10, "count", "Iterations between checkpoints.", ge=1)  # count
    seed: int = param(  # unitless
        0, "unitless", "Seed of the GRPO run: pool sampling and the decision subsets.", ge=0
    )
    max_staleness: int = param(  # policy versions
        0,
        "policy versions",
        "Bounded staleness eta of asynchronous GRPO: rollouts keep running while the learner"
        " updates, and a group is trained at version v only if its oldest decision was"
        " served by version >= v - eta (older groups are discarded and counted); 0 is the"
        " synchronous loop (collect, update, publish).",
        ge=0,
    )
    job_timeout_s: float = param(  # s
        300.0, "s", "A rollout job not back this long after dispatch is sent again.", gt=0
    )
    max_job_attempts: int = param(  # count
        3,
        "count",
        "Failed attempts (a worker's report of a seed or worker failure, or a timeout while "
        "inference servers were up) after which a job is dropped from its iteration; a seed "
        "dropped after a failure of its own is not drawn again.",
        ge=1,
    )
    infra_backoff_s: float = param(  # s
        2.0, "s", "Wait before resending a job after an infrastructure failure (no inference "
        "server, a server error, a timeout while none was up); doubled per retry. Never an "
        "attempt of the seed.", gt=0,
    )  # fmt: skip
    infra_backoff_max_s: float = param(  # s
        60.0, "s", "Longest wait between infrastructure retries of a job.", gt=0
    )
    max_infra_retries: int = param(  # count
        30, "count", "Infrastructure retries after which a job is dropped from its iteration "
        "(its seed is never quarantined for them).", ge=1,
    )  # fmt: skip
    republish_every_s: float = param(  # s
        5.0, "s", "Least time between republishing the current weights to an announced "
        "inference server that serves another (run, epoch, version).", gt=0,
    )  # fmt: skip

    def _check(self) -> None:
        require(self, "infra_backoff_s", "<=", "infra_backoff_max_s")
        if len(set(self.trackers)) != len(self.trackers):
            raise ConfigError("trackers", f"expected each tracker once, got {list(self.trackers)}")
