"""``navrl learner``: online GRPO over the fleet, with checkpoints a restart resumes from.

Per iteration: draw B pool entries with pairwise-distinct scenes (without replacement across
iterations; with ``learner.grpo.refill`` more until B groups differ), send one job (G rollouts)
per seed to the announced worker that owns its scene hash, wait until every group member is
back (re-dispatching the jobs of workers that vanish, time out or report a failure, ignoring
duplicates; a job that keeps failing is dropped with its group, and a seed dropped after a
failure of its own is quarantined: never drawn again, also after a restart; infrastructure
failures only wait and retry, see :mod:`learner.grpo.dispatcher`), run one GRPO update, publish
the new weights (signed chunks), append the metrics to ``metrics.jsonl`` (and hand them to
the trackers of ``learner.trackers``: :mod:`learner.grpo.trackers`), publish them on the
status topic, and checkpoint (policy safetensors, optimiser state safetensors, a JSON
state with iteration, version, run id, epoch, the pool sampler's and the trainer's RNG
states and the pool path).

Every fleet message is sealed and opened under the fleet key (:mod:`rl_service.net.envelope`);
workers and inference servers are members only once their signed announcements arrive
(:mod:`rl_service.net.membership`). Weights versions belong to a run: the run id is made on the
first start, and each start takes the next epoch, written (``epoch.json``, atomically)
before any weights go out; the learner publishes its current version on start, announces
(run id, epoch, version), and republishes to an announced server that serves anything else.

The fleet I/O (memberships, subscriptions, result intake, publishing weights and status) is
:mod:`learner.grpo.fleet`, and a start (where it resumes, its epoch, the state restored and
the state each checkpoint saves) is :mod:`learner.grpo.resume`; this module is the iteration
loop over them. With
``learner.max_staleness`` >= 1 the loop is :mod:`learner.grpo.asyncloop` instead (rollouts
keep running while the learner updates, groups admitted by the staleness gate); at 0 it is
the synchronous loop below, which only adds the staleness and busy-fraction keys to its
metrics. Its jobs go out once the servers announce the current version, and a result with an
older decision is refused and run again (:meth:`~learner.grpo.fleet.Fleet.collect`), so every
decision it trains is of the current version (``swap_wait_s`` and ``stale_results_refused``
per iteration say what that took).

Every :data:`GC_EVERY` iterations the learner runs a full garbage collection
(:func:`collect_garbage`): the cycles its checkpoints and weights payloads leave would
otherwise wait thousands of iterations for CPython's own.

Offers:
    main, LearnerArgs, collect_iteration (with the refill), Rolled, collect_garbage,
    GC_EVERY.
"""

from __future__ import annotations

import gc
import json
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from learner.distributed import Ranks
from learner.grpo.asyncloop import AsyncLoop
from learner.grpo.dispatcher import Dispatcher
from learner.grpo.fleet import Fleet, publish_status, publish_weights
from learner.grpo.pool import PoolSampler, bin_counts, group_jobs, load_pool
from learner.grpo.resume import (
    checkpoint_state,
    pool_sampler,
    restore_trainer,
    resume_point,
    start_epoch,
)
from learner.grpo.runstate import save_checkpoint
from learner.grpo.seeds import torch_seed
from learner.grpo.staleness import staleness_metrics
from learner.grpo.trackers import open_trackers
from learner.grpo.trainer import GRPOTrainer, group_shares, groups_by_job, iteration_metrics
from rl_service.config import NavrlConfig
from rl_service.net.envelope import FleetAuth
from rl_service.net.keys import ROLE_LEARNER, Keys
from rl_service.net.membership import Announcer
from rl_service.net.messages import (
    RolloutResult,
)
from rl_service.net.signing import learner_signer
from rl_service.net.transport import open_session
from rl_service.policy import (
    checkpoint_codebook,
    load_any,
    prepare_for_rl,
    rl_reference,
)
from rl_service.runtime.startlog import log_start

__all__ = ["GC_EVERY", "LearnerArgs", "Rolled", "collect_garbage", "collect_iteration", "main"]

GC_EVERY = 100  # iterations between the learner's full garbage collections


@dataclass(frozen=True)
class LearnerArgs:
    """Process arguments."""

    learner_id: str
    run_dir: str
    sft_checkpoint: str
    pool: str
    connect: tuple[str, ...] = ()
    iterations: int | None = None


def _entry_key(entry) -> str:
    """A pool entry's (or job's) identity across restarts: ``task/scene_id/seed``."""
    return f"{entry.task}/{entry.scene_id}/{entry.seed}"


def _version_lag(got: list[RolloutResult], version: int) -> float:
    """Versions between the policy that was updated and the oldest one that acted."""
    if not got:
        return 0.0
    return float(version - 1 - min(int(r.policy_versions.min()) for r in got))


def _check_ratio(record: dict, epochs: int, it: int) -> None:
    """Warn when rollouts of the current policy do not score an importance ratio of 1.

    Then the fleet samples another distribution than the learner scores: an inference
    server at another ``inference.temperature``, or serving other weights. Under an
    off-policy correction (``behaviour_weight_mean`` in the record) the ratio is 1 by
    construction (the proximal policy is the one updated), so the behaviour weight
    ``pi_prox / pi_behaviour`` is checked instead, where every trained decision was served
    by the proximal policy itself (``staleness_max`` 0: lag-0 decisions only).
    """
    name, ratio = "importance ratio", record.get("ratio_mean")
    if "behaviour_weight_mean" in record:
        name, ratio = "behaviour weight", record["behaviour_weight_mean"]
        if record.get("staleness_max", 0.0) != 0:
            return  # older decisions weigh in: their weight is not 1, by design
    if epochs == 1 and record["version_lag"] == 0 and ratio is not None and abs(ratio - 1) > 0.05:
        print(
            f"navrl learner: iteration {it}: mean {name} {ratio:.3f} on rollouts of "
            "the current policy (expected 1): do the inference servers run the learner's "
            "inference.temperature and weights?",
            file=sys.stderr,
            flush=True,
        )


def _sync_loop_metrics(record: dict, train: list, before: int, stats: dict) -> dict:
    """Staleness and busy fractions of a synchronous iteration (the asynchronous loop's keys).

    The fleet is busy while the iteration rolls out and idle while it updates; the learner
    the other way round.
    """
    wall = max(record["rollout_s"] + record["update_s"], 1e-9)
    flat, hist = staleness_metrics(train, before, 0, stats)
    return {
        "max_staleness": 0,
        "learner_busy_fraction": record["update_s"] / wall,
        "fleet_busy_fraction": record["rollout_s"] / wall,
        **flat,
        "staleness_histogram": hist,
        **{f"staleness_hist/{k}": n for k, n in enumerate(hist)},
    }


def _report_dropped(disp: Dispatcher, it: int, quarantined: list[str]) -> list[str]:
    """Warn about the jobs the dispatcher gave up on; quarantine seeds that failed for good."""
    out = []
    for d in disp.dropped.values():
        key = _entry_key(d.job)
        out.append(f"{key}: {d.reason}"[:1000])
        note = ""
        if d.reported and key not in quarantined:
            quarantined.append(key)
            note = " (quarantined: not drawn again)"
        print(
            f"navrl learner: iteration {it}: dropped job {d.job.job_id} ({key}) after "
            f"{d.reason}{note}",
            file=sys.stderr,
            flush=True,
        )
    return out


@dataclass
class Rolled:
    """One iteration's rollouts: complete groups, the entries drawn, dispatch counts."""

    results: list[RolloutResult]
    entries: list
    dispatchers: list[Dispatcher]
    refills: int = 0

    @property
    def counts(self) -> dict[str, int]:
        """Redispatches, duplicates and failures summed over the iteration's dispatchers."""
        keys = ("redispatches", "duplicates", "failures", "invalid")
        return {k: sum(getattr(d, k) for d in self.dispatchers) for k in keys}


def collect_iteration(fleet, sampler: PoolSampler, cfg: NavrlConfig, it: int, version, codebook):
    """Draw ``batch_seeds`` seeds, roll them out; with refill, more until enough differ.

    The refill draws, on scenes this iteration has not used, as many seeds as informative
    groups are missing, round after round, until ``batch_seeds`` groups differ or
    ``refill_max_factor x batch_seeds`` seeds were rolled out (the bound: a pool whose groups
    never differ cannot stall the learner).

    Args:
        fleet: ``collect(jobs, it) -> (complete-group results, Dispatcher)``.
        sampler: The run's seed sampler.
        cfg: The run's config (``learner.grpo``: batch_seeds, refill, refill_max_factor).
        it: The iteration.
        version: The policy version the jobs expect.
        codebook: The served policy's codebook hash.

    Returns:
        :class:`Rolled`.
    """
    g = cfg.learner.grpo
    entries = sampler.draw(g.batch_seeds)
    got, disp = fleet.collect(group_jobs(entries, it, cfg, version, codebook), it)
    out = Rolled(got, entries, [disp])
    budget = int(g.refill_max_factor * g.batch_seeds)
    while g.refill and not fleet.stop.is_set():
        want = min(g.batch_seeds - len(_informative(out.results)), budget - len(out.entries))
        if want <= 0:
            break
        more = sampler.draw(want, {e.scene_id for e in out.entries})
        out.refills += 1
        jobs = group_jobs(more, it, cfg, version, codebook, tag=f"it{it}r{out.refills}-")
        extra, disp = fleet.collect(jobs, it)
        out.results += extra
        out.entries += more
        out.dispatchers.append(disp)
    return out


def collect_garbage(it: int, every: int = GC_EVERY) -> bool:
    """A full ``gc.collect()`` at every ``every``-th iteration; True if it ran.

    Each iteration's serialisation leaves reference cycles: ``safetensors.torch``'s ``save``
    and ``save_file`` cast every tensor's pointer with ``ctypes.cast``, whose result refers
    to itself (about 200 cycles per checkpoint, 50 per weights payload), and ``json.dumps``
    with ``indent`` builds its encoder from closures. Those a collection finds alive (while
    the save runs) are promoted, and CPython collects its oldest generation only once the
    objects promoted since its last full collection exceed a quarter of those it holds: with
    the learner's ~300k long-lived objects and ~18 promoted per iteration, some 4,000
    iterations. Until then the garbage holds memory: the learner's RSS rose ~5 KB per
    iteration over an hour's soak (issue 29; ``docs/results/issue29/``). A full collection
    every ``every`` iterations bounds it to ``every`` iterations' garbage, for about a
    quarter of a second (300k objects) each time.
    """
    if every <= 0 or it % every:
        return False
    gc.collect()
    return True


def _informative(results: list[RolloutResult]) -> list[str]:
    """Job ids of the groups whose rewards differ (the others carry no policy gradient)."""
    groups = groups_by_job(results).items()
    return [j for j, members in groups if np.ptp([m.reward for m in members]) > 0]


def main(
    cfg: NavrlConfig,
    args: LearnerArgs,
    stop: threading.Event | None = None,
    ranks: Ranks | None = None,
) -> int:
    """Run GRPO iterations; resumes from ``run_dir`` if a state file is there.

    Seeds are drawn without replacement (:class:`PoolSampler`: an entry comes back only once
    its bin is used up; ``revisits`` counts those). With ``learner.grpo.refill`` an
    iteration whose groups all scored alike (no gradient) draws more seeds, on scenes it has
    not used, until ``batch_seeds`` groups differ or ``refill_max_factor x batch_seeds``
    seeds were rolled out; the update then uses the informative groups only (DAPO's dynamic
    sampling).

    Every generator of the run comes from ``learner.seed`` by :mod:`learner.grpo.seeds` (one
    ``SeedSequence``, one child each: the sampler, the trainer's subsets and placebo
    permutations, the global torch generator); a resume restores each one's saved state.
    A state written before that scheme (no ``seeding`` key) resumes as it ran: the placebo
    permutations then share the subsets' generator.

    With ``ranks`` of several processes (``--nproc N``, :mod:`learner.distributed`) every
    rank loads the same checkpoint (or resume state); rank 0 runs the loop below, and each
    update is scored by all ranks (:meth:`GRPOTrainer.follow` on ranks 1..N-1). A rank that
    exits early stops the loop at once.
    """
    stop = stop or threading.Event()
    ranks = ranks or Ranks()
    ranks.on_failure(stop.set)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    run = Path(args.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    signer = learner_signer(cfg.transport, run) if ranks.leader else None  # weights, jobs
    g = cfg.learner.grpo
    shares = {
        "mixed": cfg.learner.pool.share_mixed,
        "always": cfg.learner.pool.share_always,
        "never": cfg.learner.pool.share_never,
    }
    begin = resume_point(run, args.pool, args.sft_checkpoint, ranks.leader)
    state, start_it, version = begin.state, begin.iteration, begin.version
    pool_path = begin.pool_path
    quarantined = begin.quarantined  # pool entries (_entry_key) whose job failed for good
    pool = load_pool(pool_path)
    sampler = pool_sampler(pool, shares, begin, cfg.learner.seed)
    pool_keys = {e.key for e in pool}
    policy = prepare_for_rl(load_any(begin.policy_path, cfg), cfg)  # either backend
    reference = rl_reference(policy, args.sft_checkpoint, cfg)  # None: adapters disabled
    codebook = checkpoint_codebook(args.sft_checkpoint)
    policy.policy_version = version
    trainer = GRPOTrainer(
        policy,
        reference,
        g,
        cfg.learner.seed,
        cfg.inference.temperature,
        ranks=ranks,
        max_staleness=cfg.learner.max_staleness,
    )
    torch.manual_seed(torch_seed(cfg.learner.seed))  # every rank alike (LoRA dropout, ...)
    if state is not None:
        restore_trainer(run, trainer, state)
    if not ranks.leader:  # ranks 1..N-1 score their share of rank 0's updates, then leave
        trainer.follow()
        return 0
    total = args.iterations if args.iterations is not None else cfg.learner.iterations
    keys = Keys(cfg.transport.namespace)
    auth = FleetAuth.from_config(cfg.transport, f"{ROLE_LEARNER}/{args.learner_id}")
    connect = args.connect or cfg.transport.connect
    metrics_file = run / "metrics.jsonl"
    # on disk before any weights of this epoch go out
    run_id, epoch = start_epoch(run, state, cfg.transport.run_id)
    print(
        f"navrl learner: run {run_id} epoch {epoch}, from iteration {start_it} version {version}",
        file=sys.stderr,
        flush=True,
    )

    def served() -> tuple[str, int, int]:  # what the learner serves now (read at call time)
        return run_id, epoch, version

    with (
        open_trackers(cfg, run, start_it, run_id) as trackers,  # learner.trackers: TensorBoard...
        open_session(cfg.transport, mode="client", connect=connect, listen=[]) as session,
        Announcer(
            session, keys, auth, ROLE_LEARNER, args.learner_id, cfg.transport.announce_every_s,
            served,
        ) as announcer,
    ):  # fmt: skip
        log_start(
            "learner", args.learner_id, cfg, connect, weights_run=run_id, epoch=epoch,
            iteration=f"{start_it}/{total}", policy_version=version, run_dir=run,
        )  # fmt: skip

        def publish() -> None:  # the current version (read at call time)
            publish_weights(session, keys, auth, policy, version, signer, run_id, epoch)

        fleet = Fleet(session, keys, cfg, stop, auth, served, publish, signer)
        publish()  # every start: the servers follow this run and epoch from now on
        fleet.published()
        fleet.settle(2 * cfg.transport.announce_every_s + 0.5)

        def finish(it: int, record: dict) -> None:  # write, log, checkpoint, announce
            _check_ratio(record, g.epochs, it)
            with metrics_file.open("a") as f:
                f.write(json.dumps(record) + "\n")
            trackers.log(record, step=it)
            if it % cfg.learner.checkpoint_every == 0 or it == total:  # saved before announced
                saved = checkpoint_state(
                    it, version, pool_path, sampler, trainer, quarantined, run_id, epoch
                )
                save_checkpoint(run, trainer, saved)
            publish_status(fleet, args.learner_id, it, record, run_id)
            collect_garbage(it)  # the serialisers' reference cycles, before they pile up

        def advance(v: int) -> None:  # the asynchronous loop's update went through
            nonlocal version
            version = v
            policy.policy_version = version
            publish()
            fleet.published()
            announcer.poke()

        def report(disp, it: int) -> list[str]:
            out = _report_dropped(disp, it, quarantined)
            sampler.exclude(q for q in quarantined if q in pool_keys)
            return out

        it = start_it
        if cfg.learner.max_staleness >= 1:  # asynchronous: learner.grpo.asyncloop
            loop = AsyncLoop(
                cfg, fleet, sampler, trainer, codebook, epoch, version, advance, finish, report
            )
            it = loop.run(start_it, total)
        while it < total and not stop.is_set():
            t_start = time.perf_counter()
            waited0, stale0 = fleet.swap_wait_s, fleet.stale_refused  # this iteration's below
            roll = collect_iteration(fleet, sampler, cfg, it, version, codebook)
            got, entries, counts = roll.results, roll.entries, roll.counts
            dropped = []
            for disp in roll.dispatchers:
                dropped += _report_dropped(disp, it, quarantined)
            sampler.exclude(q for q in quarantined if q in pool_keys)
            if stop.is_set():
                break
            rollout_s = time.perf_counter() - t_start
            shares_all = group_shares(list(groups_by_job(got).values()))
            if g.refill:  # the first batch_seeds informative groups, in draw order
                keep = set(_informative(got)[: g.batch_seeds])
                train = [r for r in got if r.job_id in keep]
            else:
                train = got
            before = version  # the proximal policy of this update
            stats = trainer.update(train) if train else {}  # {}: nothing to learn from
            if stats.get("update_skipped"):
                print(
                    f"navrl learner: iteration {it + 1}: update skipped ({stats['skip_reason']})",
                    file=sys.stderr,
                    flush=True,
                )
            elif train:
                version += 1
                policy.policy_version = version
                publish()
                fleet.published()
                announcer.poke()
            it += 1
            record = {
                "iteration": it,
                "policy_version": version,
                "rollout_s": rollout_s,
                "update_s": time.perf_counter() - t_start - rollout_s,
                "episodes": len(got),
                "redispatches": counts["redispatches"],
                "duplicates": counts["duplicates"],
                "job_failures": counts["failures"],
                "invalid_results": counts["invalid"],
                "dropped_jobs": len(dropped),
                "infra_failures": sum(d.infra_failures for d in roll.dispatchers),
                "infra_waits": sum(d.infra_waits for d in roll.dispatchers),
                "epoch": epoch,
                "quarantined": len(quarantined),
                "version_lag": _version_lag(got, version),
                "swap_wait_s": fleet.swap_wait_s - waited0,  # servers swapping to this version
                "stale_results_refused": fleet.stale_refused - stale0,  # older decisions
                "seeds_rolled": len(entries),
                "refill_rounds": roll.refills,
                "drawn": [e.key for e in entries],
                "groups_trained": len({r.job_id for r in train}),
                "learner_ranks": ranks.world,  # processes the update ran on (--nproc)
                "revisits": sampler.revisits,
                **(iteration_metrics(got) if got else {}),
                **stats,
                **{f"rolled/{k}": v for k, v in shares_all.items()},
                **{f"pool/{b}": float(n) for b, n in bin_counts(pool).items()},
                **({"dropped": dropped} if dropped else {}),
            }
            record.update(_sync_loop_metrics(record, train, before, stats))
            finish(it, record)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):  # shutting down already: a late
                signal.signal(sig, signal.SIG_IGN)  # stop request must not kill the exit
    return 0
