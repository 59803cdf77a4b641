"""``navrl learner``: online GRPO over the fleet, with checkpoints a restart resumes from.

Per iteration: draw B pool entries with pairwise-distinct scenes (without replacement across
iterations; with ``learner.grpo.refill`` more until B groups differ), send one job (G rollouts)
per seed to the worker that owns its scene hash, wait until every group member is back
(re-dispatching the jobs of workers that vanish, time out or report a failure, ignoring
duplicates; a job that keeps failing is dropped with its group, and a seed dropped after a
reported failure is quarantined: never drawn again, also after a restart), run one GRPO
update, publish the new weights (signed chunks), append the metrics to
``metrics.jsonl``, publish them on the status topic, and checkpoint (policy safetensors,
optimiser state safetensors, a JSON state with iteration, version, the pool sampler's and the
trainer's RNG states and the pool path).

Offers:
    main, LearnerArgs, read_iteration, collect_iteration (with the refill), Rolled.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from learner.dispatcher import Dispatcher
from learner.pool import PoolSampler, bin_counts, group_jobs, load_pool
from learner.runstate import STATE_FILE, load_state, save_checkpoint, trim_metrics
from learner.trainer import GRPOTrainer, group_shares, iteration_metrics
from learner.validate import check_result
from rl_service.config import NavrlConfig
from rl_service.keys import ROLE_LEARNER, ROLE_SIM_WORKER, Keys
from rl_service.messages import (
    JobFailure,
    MessageError,
    RolloutResult,
    StatusRecord,
    decode,
    split_weights,
)
from rl_service.policy import codebook_hash, load_policy
from rl_service.tokens import Vocabulary
from rl_service.transport import open_session, put_message

__all__ = ["LearnerArgs", "Rolled", "collect_iteration", "main", "read_iteration"]


@dataclass(frozen=True)
class LearnerArgs:
    """Process arguments."""

    learner_id: str
    run_dir: str
    sft_checkpoint: str
    pool: str
    connect: tuple[str, ...] = ()
    iterations: int | None = None


def _kind(sample) -> str:
    """``"PUT"`` for a liveliness token that appeared, ``"DELETE"`` for one that vanished."""
    import zenoh

    return "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"


def _weights_payload(policy) -> bytes:
    from safetensors.torch import save

    return save({k: v.detach().contiguous() for k, v in policy.model.state_dict().items()})


def read_iteration(run_dir: str | Path, from_metrics: bool = False) -> int:
    """Iterations a run has finished: its checkpoint state's (0 without one).

    With ``from_metrics`` the last row of ``metrics.jsonl`` instead (ahead of the checkpoint
    between saves; for progress lines).
    """
    run = Path(run_dir)
    if from_metrics:
        from rl_service.status import read_metrics

        try:
            rows = read_metrics(run)
        except (FileNotFoundError, ValueError):  # not written yet, or a line half-written
            return 0
        return int(rows[-1]["iteration"]) if rows else 0
    state = run / STATE_FILE
    return int(json.loads(state.read_text())["iteration"]) if state.is_file() else 0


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
    server at another ``inference.temperature``, or serving other weights.
    """
    ratio = record.get("ratio_mean")
    if epochs == 1 and record["version_lag"] == 0 and ratio is not None and abs(ratio - 1) > 0.05:
        print(
            f"navrl learner: iteration {it}: mean importance ratio {ratio:.3f} on rollouts of "
            "the current policy (expected 1): do the inference servers run the learner's "
            "inference.temperature and weights?",
            file=sys.stderr,
            flush=True,
        )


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


class _Fleet:
    """The learner's side of the fleet: membership, job dispatch and the results coming back.

    Callbacks only enqueue; :meth:`collect` runs one batch of jobs to completion (or until
    ``stop``) through a fresh :class:`Dispatcher`, sending each job to the live worker that
    owns its scene.
    """

    def __init__(self, session, keys: Keys, cfg: NavrlConfig, stop: threading.Event) -> None:
        self.session, self.keys, self.cfg, self.stop = session, keys, cfg, stop
        self.events: queue.Queue = queue.Queue()
        self.results: queue.Queue = queue.Queue()  # (message class, payload) from the fleet
        self.live: set[str] = set()
        self.vocab = Vocabulary.from_config(cfg.tokens)
        self.image_hw = (cfg.sim.image_height, cfg.sim.image_width)
        self.max_steps = cfg.sim.max_steps
        session.liveliness().declare_subscriber(
            keys.alive_all(ROLE_SIM_WORKER),
            lambda s: self.events.put((_kind(s), keys.parse_alive(str(s.key_expr))[1])),
            history=True,
        )
        for topic, cls in ((keys.results(), RolloutResult), (keys.failures(), JobFailure)):
            session.declare_subscriber(
                topic, lambda s, cls=cls: self.results.put((cls, bytes(s.payload.to_bytes())))
            )

    def collect(self, jobs: list, it: int) -> tuple[list[RolloutResult], Dispatcher]:
        """Run ``jobs`` of iteration ``it``; returns the results of complete groups only."""
        lc = self.cfg.learner
        disp = Dispatcher(lc.job_timeout_s, max_attempts=lc.max_job_attempts)
        pending = list(disp.submit(jobs))
        got: list[RolloutResult] = []
        while disp.outstanding and not self.stop.is_set():
            while True:  # membership first, so assignments go to live workers
                try:
                    kind, wid = self.events.get_nowait()
                except queue.Empty:
                    break
                if kind == "PUT":
                    self.live.add(wid)
                else:  # at once: a worker restarted under its id has lost its queue
                    self.live.discard(wid)
                    pending += disp.worker_lost(wid)
            if self.live - disp.workers:  # all newcomers at once: waiting jobs meet their owner
                pending += disp.worker_joined(*sorted(self.live - disp.workers))
            for a in [a for a in pending if a.worker]:
                put_message(self.session, self.keys.jobs(a.worker), a.job)
            pending = [a for a in pending if not a.worker]
            try:
                cls, data = self.results.get(timeout=0.2)
                msg = decode(data, cls)
                if msg.iteration != it:
                    pass  # a late message of an earlier iteration
                elif isinstance(msg, JobFailure):
                    pending += disp.on_failure(msg)
                elif (job := disp.job(msg.job_id)) is not None and (
                    why := check_result(msg, job, self.vocab, self.image_hw, self.max_steps)
                ):
                    print(f"navrl learner: {msg.job_id}: {why}", file=sys.stderr, flush=True)
                    pending += disp.on_invalid(msg, why)
                elif disp.on_result(msg):
                    got.append(msg)
            except queue.Empty:
                pass
            except MessageError:
                pass  # a malformed message is dropped; its job times out and runs again
            pending += disp.check_timeouts()
        return [r for r in got if r.job_id not in disp.dropped], disp  # no partial groups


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


def _informative(results: list[RolloutResult]) -> list[str]:
    """Job ids of the groups whose rewards differ (the others carry no policy gradient)."""
    by_job: dict[str, list[float]] = {}
    for r in results:
        by_job.setdefault(r.job_id, []).append(r.reward)
    return [j for j, rewards in by_job.items() if np.ptp(rewards) > 0]


def main(cfg: NavrlConfig, args: LearnerArgs, stop: threading.Event | None = None) -> int:
    """Run GRPO iterations; resumes from ``run_dir`` if a state file is there.

    Seeds are drawn without replacement (:class:`PoolSampler`: an entry comes back only once
    its bin is used up; ``revisits`` counts those). With ``learner.grpo.refill`` an
    iteration whose groups all scored alike (no gradient) draws more seeds, on scenes it has
    not used, until ``batch_seeds`` groups differ or ``refill_max_factor x batch_seeds``
    seeds were rolled out; the update then uses the informative groups only (DAPO's dynamic
    sampling).
    """
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    key = os.environ.get(cfg.transport.shared_key_env, "").encode()
    if not key:
        raise RuntimeError(
            f"environment variable {cfg.transport.shared_key_env} (fleet HMAC key) "
            "is not set: weights cannot be signed"
        )
    run = Path(args.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    g = cfg.learner.grpo
    shares = {
        "mixed": cfg.learner.pool.share_mixed,
        "always": cfg.learner.pool.share_always,
        "never": cfg.learner.pool.share_never,
    }
    start_it, version, pool_path = 0, 0, args.pool
    latest = args.sft_checkpoint
    quarantined: list[str] = []  # pool entries (_entry_key) whose job failed for good
    state = load_state(run)
    if state is not None:  # resume
        start_it, version, pool_path = state["iteration"], state["policy_version"], state["pool"]
        quarantined = list(state.get("quarantined", []))
        latest = state["policy_path"]
    cut = trim_metrics(run, start_it)  # iterations run after the checkpoint, before a kill
    if cut:
        print(
            f"navrl learner: resuming at iteration {start_it}: {cut} metrics rows of a run "
            "killed after its last checkpoint are redone",
            file=sys.stderr,
            flush=True,
        )
    pool = load_pool(pool_path)
    if state is not None and "sampler" in state:
        sampler = PoolSampler.from_state(pool, shares, state["sampler"])
    else:
        sampler = PoolSampler(pool, shares, cfg.learner.seed)
    sampler.exclude(q for q in quarantined if q in {e.key for e in pool})
    policy, reference = load_policy(latest), load_policy(args.sft_checkpoint)
    codebook = codebook_hash(reference)
    policy.policy_version = version
    trainer = GRPOTrainer(policy, reference, g, cfg.learner.seed, cfg.inference.temperature)
    if state is not None:
        load_state(run, trainer)  # the optimiser's moments
        if "trainer_rng" in state:
            trainer.rng.bit_generator.state = state["trainer_rng"]
    total = args.iterations if args.iterations is not None else cfg.learner.iterations
    keys = Keys(cfg.transport.namespace)
    connect = args.connect or cfg.transport.connect
    metrics_file = run / "metrics.jsonl"
    with open_session(cfg.transport, mode="client", connect=connect, listen=[]) as session:
        fleet = _Fleet(session, keys, cfg, stop)
        token = session.liveliness().declare_token(keys.alive(ROLE_LEARNER, args.learner_id))

        def publish_weights() -> None:
            for chunk in split_weights(_weights_payload(policy), version, key):
                put_message(session, keys.weights(), chunk)

        publish_weights()
        it = start_it
        while it < total and not stop.is_set():
            t_start = time.perf_counter()
            roll = collect_iteration(fleet, sampler, cfg, it, version, codebook)
            got, entries, counts = roll.results, roll.entries, roll.counts
            dropped = []
            for disp in roll.dispatchers:
                dropped += _report_dropped(disp, it, quarantined)
            sampler.exclude(q for q in quarantined if q in {e.key for e in pool})
            if stop.is_set():
                break
            rollout_s = time.perf_counter() - t_start
            shares_all = group_shares(_groups(got))
            if g.refill:  # the first batch_seeds informative groups, in draw order
                keep = set(_informative(got)[: g.batch_seeds])
                train = [r for r in got if r.job_id in keep]
            else:
                train = got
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
                publish_weights()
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
                "quarantined": len(quarantined),
                "version_lag": _version_lag(got, version),
                "seeds_rolled": len(entries),
                "refill_rounds": roll.refills,
                "drawn": [e.key for e in entries],
                "groups_trained": len({r.job_id for r in train}),
                "revisits": sampler.revisits,
                **(iteration_metrics(got) if got else {}),
                **stats,
                **{f"rolled/{k}": v for k, v in shares_all.items()},
                **{f"pool/{b}": float(n) for b, n in bin_counts(pool).items()},
                **({"dropped": dropped} if dropped else {}),
            }
            _check_ratio(record, g.epochs, it)
            with metrics_file.open("a") as f:
                f.write(json.dumps(record) + "\n")
            if it % cfg.learner.checkpoint_every == 0 or it == total:  # saved before announced
                save_checkpoint(
                    run,
                    trainer,
                    {
                        "iteration": it,
                        "policy_version": version,
                        "pool": pool_path,
                        "sampler": sampler.state(),  # the draws resume where they were
                        "trainer_rng": trainer.rng.bit_generator.state,  # subsets, placebo
                        "quarantined": quarantined,
                        "saved": time.time(),
                    },
                )
            put_message(
                session,
                keys.status(ROLE_LEARNER, args.learner_id),
                StatusRecord(
                    role=ROLE_LEARNER,
                    process_id=args.learner_id,
                    seq=it,
                    time=time.time(),
                    metrics={k: v for k, v in record.items() if isinstance(v, int | float)},
                ),
            )
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):  # shutting down already: a late
                signal.signal(sig, signal.SIG_IGN)  # stop request must not kill the exit
        token.undeclare()
    return 0


def _groups(results: list[RolloutResult]) -> list[list[RolloutResult]]:
    by_job: dict[str, list[RolloutResult]] = {}
    for r in results:
        by_job.setdefault(r.job_id, []).append(r)
    return list(by_job.values())
