"""DAgger: SFT, then rounds of the policy's own rollouts labelled by the oracle.

:func:`run_sft` trains the first policy (:func:`learner.sft.train.train_sft`), then per
round rolls the current policy out on new train episodes of every task family
(:func:`learner.sft.collect.collect_parallel` with the round's checkpoint as the actor,
:func:`learner.eval.agent.dagger_actor`; the oracle labels every visited state), adds the
shards to the data folder and trains on the aggregate. The import graph runs one way:
this module imports collection and training, neither imports it.

Offers:
    run_sft.
"""

from __future__ import annotations

from pathlib import Path

from learner.distributed import Ranks
from learner.sft.collect import TASK_ORDER, collect_parallel, free_seed_offset
from learner.sft.data import ExpertDataset
from learner.sft.train import SFTResult, recorded_shift, shift_stop_logit, train_sft
from rl_service.config import NavrlConfig
from rl_service.policy import check_codebook, load_any
from rl_service.tokens.rvq import RVQTokenizer

__all__ = ["run_sft"]


def _round_summary(r: int, samples: int, result: SFTResult) -> dict:
    return {
        "round": r,
        "samples": samples,
        "steps": result.steps,
        "loss": result.final_loss,
        "seconds": result.seconds,
        "stop_logit_shift": result.stop_shift,
    }


def run_sft(
    cfg: NavrlConfig,
    data_dir: str | Path,
    tokenizer_path: str | Path,
    out: str | Path,
    progress: bool = True,
    init: str | Path | None = None,
    workers: int = 1,
    ranks: Ranks | None = None,
) -> dict:
    """SFT, then ``learner.sft.dagger_rounds`` DAgger rounds; returns a JSON-ready summary.

    Round ``r < dagger_rounds`` writes ``<out>_r<r>``, the last round writes ``out``. Each
    DAgger round rolls out the current policy on ``dagger_episodes`` new train episodes
    per task family, labels every visited state with the oracle, adds the shards to
    ``data_dir`` and trains on the aggregate for ``dagger_budget_min`` at ``dagger_lr``.
    With ``init`` (a checkpoint trained with this tokenizer) the first SFT is skipped and
    the rounds start from it. The rollouts of a round run the task families in ``workers``
    processes, each loading the round's starting checkpoint. With ``ranks`` every rank
    trains (:func:`train_sft`); rank 0 alone collects, writes and shows progress.
    """
    tokenizer = RVQTokenizer.load(tokenizer_path)
    ds = ExpertDataset.load(data_dir)
    out = Path(out)
    s = cfg.learner.sft
    ranks = ranks or Ranks()
    progress = progress and ranks.leader
    if init is not None:
        if s.dagger_rounds == 0:
            raise ValueError(
                "init: continuing from a checkpoint needs learner.sft.dagger_rounds >= 1"
            )
        policy = load_any(init, cfg)
        check_codebook(policy, tokenizer)
        meta = policy.meta
        steps, loss = int(meta.get("sft_steps", 0)), float(meta.get("train_loss", float("nan")))
        result = SFTResult(Path(init), steps, 0.0, loss, 0, recorded_shift(policy))
    else:
        first = out if s.dagger_rounds == 0 else out.with_name(f"{out.stem}_r0{out.suffix}")
        policy, result = train_sft(cfg, ds, tokenizer, first, progress=progress, ranks=ranks)
    rounds = [_round_summary(0, len(ds.z), result)]
    for r in range(1, s.dagger_rounds + 1):
        if ranks.leader:  # the other ranks wait for the round's shards
            collect_parallel(
                cfg,
                data_dir,
                episodes_per_task=s.dagger_episodes,
                seed=free_seed_offset(
                    data_dir, TASK_ORDER, s.dagger_episodes, s.seed + 100_000 * r
                ),
                workers=workers,
                progress=progress,
                policy=(result.checkpoint, tokenizer_path),
            )
        ranks.barrier()
        ds = ExpertDataset.load(data_dir)
        shift_stop_logit(policy, -result.stop_shift)  # train on, from the trained prior
        policy, result = train_sft(
            cfg,
            ds,
            tokenizer,
            out if r == s.dagger_rounds else out.with_name(f"{out.stem}_r{r}{out.suffix}"),
            init=policy,
            progress=progress,
            budget_min=s.dagger_budget_min,
            lr=s.dagger_lr,
            ranks=ranks,
        )
        rounds.append(_round_summary(r, len(ds.z), result))
    return {"checkpoint": str(result.checkpoint), "pointing": s.pointing, "rounds": rounds}
