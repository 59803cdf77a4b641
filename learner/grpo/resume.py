"""A learner start: where a run resumes, its epoch, and the state each checkpoint saves.

A start reads the run folder's state (:func:`resume_point`: iteration, version, pool,
quarantined seeds, the policy to load; metrics rows of iterations after the last checkpoint
are dropped to be redone), takes the next epoch (:func:`start_epoch`, written before any
weights go out), rebuilds the seed sampler (:func:`pool_sampler`) and restores the trainer's
optimiser moments and generators (:func:`restore_trainer`). :func:`checkpoint_state` is the
JSON state a checkpoint saves, so the next start resumes where this one was. The files
themselves (atomic writes, safetensors, the metrics file) are :mod:`learner.grpo.runstate`.

Offers:
    EPOCH_FILE, start_epoch, Start, resume_point, pool_sampler, restore_trainer,
    checkpoint_state.
"""

from __future__ import annotations

import json
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from learner.grpo.pool import PoolSampler
from learner.grpo.runstate import (
    load_state,
    restore_rng,
    restore_torch_rng,
    rng_state,
    torch_rng_state,
    trim_metrics,
)
from learner.grpo.seeds import SEEDING
from rl_service.runtime.atomic import atomic_write

__all__ = [
    "EPOCH_FILE",
    "Start",
    "checkpoint_state",
    "pool_sampler",
    "restore_trainer",
    "resume_point",
    "start_epoch",
]

EPOCH_FILE = "epoch.json"  # the run id and the epoch of the newest start, written first


def start_epoch(run: Path, state: dict | None, hint: str = "") -> tuple[str, int]:
    """The run id and this start's epoch, written to ``epoch.json`` before it is used.

    The run id is the state's (or ``epoch.json``'s); for a new run ``hint`` (the fleet's
    ``transport.run_id``, which ``navrl up`` sets, so weights and envelopes name one run),
    else a new random one. The epoch is one more than the last start's (0 for the first).
    Written atomically before any weights are published, so no two starts of a run publish
    under one epoch, also when one was killed before its first checkpoint.
    """
    path = run / EPOCH_FILE
    last = json.loads(path.read_text()) if path.is_file() else {}
    run_id = (state or {}).get("run_id") or last.get("run_id") or hint or uuid.uuid4().hex
    previous = [e for e in (last.get("epoch"), (state or {}).get("epoch")) if e is not None]
    epoch = max(previous) + 1 if previous else 0
    atomic_write(path, json.dumps({"run_id": run_id, "epoch": epoch}).encode())
    return run_id, epoch


@dataclass
class Start:
    """Where a start of the learner begins: a new run's defaults, or the saved state's."""

    iteration: int  # iterations done
    version: int  # the policy version of ``policy_path``
    pool_path: str
    policy_path: str  # the checkpoint to load: the SFT one, or the run's latest
    state: dict | None = None  # the saved JSON state (None: a new run)
    quarantined: list[str] = field(default_factory=list)  # pool entry keys never drawn again


def resume_point(run: Path, pool: str, sft_checkpoint: str, leader: bool = True) -> Start:
    """The run folder's state as a :class:`Start` (a new run: iteration 0, the SFT policy).

    The ``leader`` (rank 0, who alone writes the run folder) drops the metrics rows of
    iterations run after the last checkpoint, before a kill: they are redone.
    """
    state = load_state(run)
    if state is None:
        return Start(0, 0, pool, sft_checkpoint)
    start = Start(
        state["iteration"],
        state["policy_version"],
        state["pool"],
        state["policy_path"],
        state,
        list(state.get("quarantined", [])),
    )
    cut = trim_metrics(run, start.iteration) if leader else 0
    if cut:
        print(
            f"navrl learner: resuming at iteration {start.iteration}: {cut} metrics rows of a "
            "run killed after its last checkpoint are redone",
            file=sys.stderr,
            flush=True,
        )
    return start


def pool_sampler(pool: list, shares: dict[str, float], start: Start, seed: int) -> PoolSampler:
    """The run's seed sampler: the saved one's draws resumed, or a new one from ``seed``.

    Entries of ``start.quarantined`` that are in ``pool`` are excluded.
    """
    if start.state is not None and "sampler" in start.state:
        sampler = PoolSampler.from_state(pool, shares, start.state["sampler"])
    else:
        sampler = PoolSampler(pool, shares, seed)
    keys = {e.key for e in pool}
    sampler.exclude(q for q in start.quarantined if q in keys)
    return sampler


def restore_trainer(run: Path, trainer, state: dict) -> None:
    """The saved optimiser moments and generators back into ``trainer`` (and torch's).

    A state written before :mod:`learner.grpo.seeds` (no ``seeding`` key) drew the placebo
    permutations from the subsets' generator: the trainer keeps that one shared generator.
    """
    load_state(run, trainer)  # the optimiser's moments
    if "trainer_rng" in state:
        restore_rng(trainer.rng, state["trainer_rng"], "trainer_rng")  # has_uint32 too
    if state.get("seeding") == SEEDING:
        restore_rng(trainer.placebo_rng, state["placebo_rng"], "placebo_rng")
    else:  # the run began with one trainer generator for both: it keeps it so
        trainer.placebo_rng = trainer.rng
    if "torch_rng" in state:
        restore_torch_rng(state["torch_rng"])


def _seeding(trainer) -> dict:
    """The state's ``seeding`` (and ``placebo_rng``), or none for a run of the old scheme.

    A run begun before :mod:`learner.grpo.seeds` drew its placebo permutations from the
    subsets' generator: it keeps that one shared generator, and its state says nothing new.
    """
    if trainer.placebo_rng is trainer.rng:
        return {}
    return {"seeding": SEEDING, "placebo_rng": rng_state(trainer.placebo_rng)}


def checkpoint_state(
    it: int,
    version: int,
    pool_path: str,
    sampler: PoolSampler,
    trainer,
    quarantined: list[str],
    run_id: str,
    epoch: int,
) -> dict:
    """The JSON state a checkpoint after iteration ``it`` saves beside the policy."""
    return {
        "iteration": it,
        "policy_version": version,
        "pool": pool_path,
        "sampler": sampler.state(),  # the draws resume where they were
        "trainer_rng": rng_state(trainer.rng),  # subsets; whole
        "torch_rng": torch_rng_state(),
        **_seeding(trainer),  # the placebo's generator and how it was seeded
        "quarantined": quarantined,
        "run_id": run_id,
        "epoch": epoch,
        "saved": time.time(),
    }
