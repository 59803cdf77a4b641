"""DAgger: SFT, then rounds of the policy's own rollouts labelled by the oracle.

:func:`run_sft` trains the first policy (:func:`learner.sft.train.train_sft`), then per
round rolls the current policy out on new train episodes of every task family
(:func:`learner.sft.collect.collect_parallel` with the round's checkpoint as the actor,
:func:`learner.eval.agent.dagger_actor`; the oracle labels every visited state), adds the
shards to the data folder and trains on the aggregate. The import graph runs one way:
this module imports collection and training, neither imports it.

A rerun of the same command resumes: a round whose checkpoint exists is loaded, not trained
again; a round's training resumes from its state (:mod:`learner.sft.resume`); a round's
collection is recorded in ``dagger_<out stem>_r<r>.json`` in the data folder (its seed offset,
then ``done``), so a finished collection is not run twice and an interrupted one has its
partial shards removed and runs again on the same seeds.

Offers:
    run_sft.
"""

from __future__ import annotations

import json
from pathlib import Path

from learner.distributed import Ranks
from learner.sft.collect import TASK_ORDER, collect_parallel, episode_seed, free_seed_offset
from learner.sft.data import ExpertDataset, shard_paths
from learner.sft.train import SFTResult, recorded_shift, shift_stop_logit, train_sft
from rl_service.config import NavrlConfig
from rl_service.policy import check_codebook, checkpoint_exists, load_any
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

    def round_out(r: int) -> Path:
        return out if r == s.dagger_rounds else out.with_name(f"{out.stem}_r{r}{out.suffix}")

    if init is not None:
        if s.dagger_rounds == 0:
            raise ValueError(
                "init: continuing from a checkpoint needs learner.sft.dagger_rounds >= 1"
            )
        policy, result = _loaded(cfg, init, tokenizer)
    elif checkpoint_exists(round_out(0)):  # a rerun: round 0 was trained before
        policy, result = _loaded(cfg, round_out(0), tokenizer)
    else:
        policy, result = train_sft(cfg, ds, tokenizer, round_out(0), progress=progress, ranks=ranks)
    rounds = [_round_summary(0, len(ds.z), result)]
    for r in range(1, s.dagger_rounds + 1):
        if r < s.dagger_rounds and checkpoint_exists(round_out(r)):  # a rerun: done before
            policy, result = _loaded(cfg, round_out(r), tokenizer)
            rounds.append(_round_summary(r, len(ExpertDataset.load(data_dir).z), result))
            continue
        if ranks.leader:  # the other ranks wait for the round's shards
            _collect_round(cfg, Path(data_dir), out, r, workers, progress, result, tokenizer_path)
        ranks.barrier()
        ds = ExpertDataset.load(data_dir)
        shift_stop_logit(policy, -result.stop_shift)  # train on, from the trained prior
        policy, result = train_sft(
            cfg,
            ds,
            tokenizer,
            round_out(r),
            init=policy,
            progress=progress,
            budget_min=s.dagger_budget_min,
            lr=s.dagger_lr,
            ranks=ranks,
        )
        rounds.append(_round_summary(r, len(ds.z), result))
    return {"checkpoint": str(result.checkpoint), "pointing": s.pointing, "rounds": rounds}


def _loaded(cfg: NavrlConfig, path: str | Path, tokenizer: RVQTokenizer) -> tuple:
    """A trained round's policy and its summary, read back from its checkpoint."""
    policy = load_any(path, cfg)
    check_codebook(policy, tokenizer)
    meta = policy.meta
    steps, loss = int(meta.get("sft_steps", 0)), float(meta.get("train_loss", float("nan")))
    return policy, SFTResult(Path(path), steps, 0.0, loss, 0, recorded_shift(policy))


def _collect_round(
    cfg: NavrlConfig,
    data_dir: Path,
    out: Path,
    r: int,
    workers: int,
    progress: bool,
    result: SFTResult,
    tokenizer_path: str | Path,
) -> None:
    """Round ``r``'s rollouts into ``data_dir``, once, resumably (see the module docstring)."""
    s = cfg.learner.sft
    n = s.dagger_episodes
    marker = data_dir / f"dagger_{out.stem}_r{r}.json"
    rec = json.loads(marker.read_text()) if marker.exists() else None
    if rec is not None and rec.get("done"):
        return
    if rec is None:
        rec = {"seed": free_seed_offset(data_dir, TASK_ORDER, n, s.seed + 100_000 * r)}
        rec["episodes_per_task"] = n
        marker.write_text(json.dumps({**rec, "done": False}))
    else:  # an interrupted collection: its partial shards go, the same seeds run again
        for task in TASK_ORDER:
            lo, hi = episode_seed(task, rec["seed"], 0), episode_seed(task, rec["seed"], n)
            for meta_path in shard_paths(data_dir, task):
                rng = json.loads(meta_path.read_text()).get("qc", {}).get("seed_range")
                if rng and lo <= rng[0] and rng[1] <= hi:
                    meta_path.with_suffix(".safetensors").unlink(missing_ok=True)
                    meta_path.unlink()
    collect_parallel(
        cfg,
        data_dir,
        episodes_per_task=n,
        seed=int(rec["seed"]),
        workers=workers,
        progress=progress,
        policy=(result.checkpoint, tokenizer_path),
    )
    marker.write_text(json.dumps({**rec, "done": True}))
