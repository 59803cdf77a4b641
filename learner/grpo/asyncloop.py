"""Asynchronous GRPO (``learner.max_staleness`` eta >= 1): rollouts keep running while it updates.

One :class:`~learner.grpo.dispatcher.Dispatcher` lives for the whole start (jobs span
updates); :class:`~learner.grpo.staleness.StalenessGate` decides which groups may start and
which may be trained. The loop, on the learner's main thread::

    while iterations remain:
        while gate.can_dispatch():     draw one seed (a scene not running nor buffered), send
                                       (once the servers announce the new weights, or 2 s)
        fleet.step(...)                results in, re-dispatches, timeouts (at most 0.2 s)
        finished groups -> gate.finished(job, oldest served version)   (or discarded)
        no update running and B admitted groups buffered -> gate.batch(), update in a thread
        update done -> version + 1, publish, gate.updated(), metrics, checkpoint, status

The update (:meth:`GRPOTrainer.update`, which on several ranks shares the admitted batch
with every rank) runs on a second thread while the main thread keeps sending jobs and taking
results, so simulator workers and inference servers never wait for it. Versions are those
the servers stamped on each decision (``RolloutResult.policy_versions``), never the time a
result arrived. Publishing the weights is a zenoh put (no reply is awaited), and nothing in
the loop waits for a server to swap.

With ``learner.grpo.refill`` a finished group whose rewards all agree is rejected (its slot
goes to a new seed) until B informative groups are buffered or ``refill_max_factor x B``
groups finished since the last update (then the informative ones buffered are trained).

Job ids carry the start's epoch (``e<epoch>s<n>-it<iteration>-0-<seed>``), so a late result
of a killed start's job is of no known job here (ignored, never trained, never counted as
lost); a resume rebuilds the gate at the resumed version with nothing in flight.

Offers:
    AsyncLoop.
"""

from __future__ import annotations

import sys
import threading
import time
import types
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from learner.grpo.fleet import Fleet, Pump
from learner.grpo.pool import PoolSampler, group_jobs
from learner.grpo.staleness import StalenessGate, oldest_version, staleness_metrics
from learner.grpo.trainer import GRPOTrainer, group_shares, groups_by_job, iteration_metrics
from rl_service.config import NavrlConfig

__all__ = ["AsyncLoop"]

_COUNTS = ("redispatches", "duplicates", "failures", "invalid", "infra_failures", "infra_waits")


@dataclass
class AsyncLoop:
    """The asynchronous iteration loop of one learner start (rank 0).

    Args:
        cfg: The run's config (``learner.max_staleness``, ``learner.grpo``).
        fleet: The learner's fleet I/O.
        sampler: The run's seed sampler.
        trainer: The GRPO trainer (``max_staleness`` given, so the loss corrects).
        codebook: The served policy's codebook hash.
        epoch: This start's epoch (in job ids).
        version: The learner's version at the start (a resumed run's).
        publish: ``publish(version)``: the new weights are the policy's now; send them.
        finish: ``finish(it, record)``: write, log, checkpoint, announce one iteration
            (the synchronous loop's tail).
        report_dropped: ``report_dropped(dispatcher_like, it) -> list[str]``: warn about
            dropped jobs (and quarantine failed seeds).
    """

    cfg: NavrlConfig
    fleet: Fleet
    sampler: PoolSampler
    trainer: GRPOTrainer
    codebook: str
    epoch: int
    version: int
    publish: Callable[[int], None]
    finish: Callable[[int, dict], None]
    report_dropped: Callable
    _seq: int = 0
    _published_at: float = 0.0  # monotonic s of the last publish
    _running: dict = field(default_factory=dict)  # job id -> pool entry
    _buffer: dict = field(default_factory=dict)  # job id -> (entry, members), admitted

    def run(self, start_it: int, total: int) -> int:
        """Iterations from ``start_it`` until ``total`` or ``fleet.stop``; the last one done."""
        g, fleet = self.cfg.learner.grpo, self.fleet
        gate = StalenessGate(self.cfg.learner.max_staleness, g.batch_seeds, self.version)
        disp = fleet.dispatcher()
        pump = Pump(disp)
        by_job: dict[str, list] = {}
        it, update, t_last = start_it, None, time.perf_counter()
        win = _Window(t_last, disp, gate.discarded)
        while it < total and not fleet.stop.is_set():
            self._dispatch(gate, pump, it)
            fleet.step(pump, lambda msg: True, wait_s=0.05 if update else 0.2)
            now = time.perf_counter()
            if self._running:
                win.fleet_busy += now - t_last
            t_last = now
            for r in pump.got:
                by_job.setdefault(r.job_id, []).append(r)
            pump.got.clear()
            self._intake(gate, disp, by_job, win)
            for job_id in gate.purge():  # too stale since an update: counted, scene free
                del self._buffer[job_id]
            if update is None and self._ready(gate, win):
                batch = [self._buffer.pop(j) for j in gate.batch()]
                update = _Update(self, gate.version, [e for e, _ in batch], batch)
                update.start()
            elif update is not None and not update.is_alive():
                if update.error is not None:
                    raise update.error
                self._finish_update(update, gate, win, it)
                it += 1
                update, win = None, _Window(time.perf_counter(), disp, gate.discarded)
        if update is not None:
            update.join()  # its result is not published: the stop came first
        return it

    def _servers_caught_up(self) -> bool:
        """Whether new groups may start: the servers serve a version they can be trained at.

        A group started now is trained at the next update's version ``v + 1`` at the latest
        if the bound is full, so its first decision must be served by ``v + 1 - eta`` or
        newer. Right after a publish the servers may still serve ``v - 1``; new groups wait
        for their announcement of the swap (they announce at once), at most
        ``2 x transport.announce_every_s`` after the publish (a server that does not swap
        is the republish's business, and then the gate's admission still holds).
        """
        want = self.version + 1 - self.cfg.learner.max_staleness
        if time.monotonic() - self._published_at > 2 * self.cfg.transport.announce_every_s:
            return True
        return all(v >= want for v in self.fleet.served_versions())

    def _dispatch(self, gate: StalenessGate, pump: Pump, it: int) -> None:
        """Start groups while the gate has room and the pool has a scene not in use."""
        if not self._servers_caught_up():
            return
        while gate.can_dispatch() and not self.fleet.stop.is_set():
            busy = {e.scene_id for e in self._running.values()}
            busy |= {e.scene_id for e, _ in self._buffer.values()}
            try:
                (entry,) = self.sampler.draw(1, busy)
            except ValueError:
                return  # every scene is running or buffered: wait for one
            self._seq += 1
            tag = f"e{self.epoch}s{self._seq}-it"
            (job,) = self.fleet.seal(
                group_jobs([entry], it, self.cfg, self.version, self.codebook, tag=tag)
            )
            gate.dispatched(job.job_id)
            self._running[job.job_id] = entry
            pump.pending += pump.disp.submit([job])

    def _intake(self, gate: StalenessGate, disp, by_job: dict, win: _Window) -> None:
        """Finished and dropped jobs leave ``running``: admitted, rejected or lost."""
        refill = self.cfg.learner.grpo.refill
        for job_id in [j for j in self._running if disp.job(j) is None]:
            entry = self._running.pop(job_id)
            members = by_job.pop(job_id, [])
            win.entries.append(entry)
            if job_id in disp.dropped:
                gate.lost(job_id)
                win.dropped.append(disp.dropped.pop(job_id))
                continue
            win.finished += 1
            win.rolled += members
            if not gate.finished(job_id, oldest_version(members)):
                continue  # too stale already (counted by the gate)
            if refill and np.ptp([m.reward for m in members]) == 0:
                gate.rejected(job_id)  # no gradient: its slot goes to a new seed
                win.rejected += 1
                continue
            self._buffer[job_id] = (entry, members)

    def _ready(self, gate: StalenessGate, win: _Window) -> bool:
        """B admitted groups buffered, or (refill) its budget of finished groups spent.

        A spent budget trains the informative groups buffered, however few (none: the
        iteration passes without an update, as in the synchronous loop), so a pool whose
        groups never differ cannot stall the learner.
        """
        g = self.cfg.learner.grpo
        if gate.buffered >= g.batch_seeds:
            return True
        return g.refill and win.finished >= g.refill_max_factor * g.batch_seeds

    def _finish_update(self, update: _Update, gate: StalenessGate, win: _Window, it: int) -> None:
        """Publish a successful update, advance the gate, hand the iteration's record over."""
        stats, train = update.stats, update.results
        before = gate.version
        if stats.get("update_skipped"):
            print(
                f"navrl learner: iteration {it + 1}: update skipped ({stats['skip_reason']})",
                file=sys.stderr,
                flush=True,
            )
        elif train:
            self.version += 1
            self.publish(self.version)
            self._published_at = time.monotonic()
        gate.updated()  # the gate's version follows the trainer's proximal policy
        if self.version != gate.version:  # a skipped update: the weights did not move
            gate.version = self.version
        gone = types.SimpleNamespace(dropped=dict(enumerate(win.dropped)))
        dropped = self.report_dropped(gone, it)
        flat, hist = staleness_metrics(train, before, gate.discarded - win.discarded0, stats)
        wall = max(time.perf_counter() - win.t0, 1e-9)
        counts = win.counts()
        record = {
            "iteration": it + 1,
            "policy_version": self.version,
            "rollout_s": wall - update.seconds,
            "update_s": update.seconds,
            "episodes": len(win.rolled),
            "redispatches": counts["redispatches"],
            "duplicates": counts["duplicates"],
            "job_failures": counts["failures"],
            "invalid_results": counts["invalid"],
            "dropped_jobs": len(dropped),
            "infra_failures": counts["infra_failures"],
            "infra_waits": counts["infra_waits"],
            "version_lag": float(before - min(int(r.policy_versions.min()) for r in train))
            if train
            else 0.0,
            "seeds_rolled": len(win.entries),
            "refill_rejected": win.rejected,
            "drawn": [e.key for e in win.entries],
            "trained": [e.key for e in update.entries],
            "trained_jobs": sorted({r.job_id for r in train}),
            "groups_trained": len(update.entries),
            "epoch": self.epoch,
            "learner_ranks": self.trainer.ranks.world,  # processes the update ran on
            "revisits": self.sampler.revisits,
            "max_staleness": gate.eta,
            "in_flight": gate.running,
            "buffered": gate.buffered,
            "learner_busy_fraction": min(1.0, update.seconds / wall),
            "fleet_busy_fraction": min(1.0, win.fleet_busy / wall),
            **flat,
            "staleness_histogram": hist,
            **{f"staleness_hist/{k}": n for k, n in enumerate(hist)},
            **(iteration_metrics(win.rolled) if win.rolled else {}),
            **stats,
            **{
                f"rolled/{k}": v
                for k, v in group_shares(list(groups_by_job(win.rolled).values())).items()
            },
            **({"dropped": dropped} if dropped else {}),
        }
        self.finish(it + 1, record)


@dataclass
class _Window:
    """What happened between two updates' ends (one iteration's record)."""

    t0: float  # perf_counter seconds
    disp: object
    discarded0: int  # the gate's discards over the run when the window opened
    fleet_busy: float = 0.0  # seconds with a job in flight
    finished: int = 0
    rejected: int = 0
    entries: list = field(default_factory=list)
    rolled: list = field(default_factory=list)
    dropped: list = field(default_factory=list)
    base: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.base = {k: getattr(self.disp, k) for k in _COUNTS}

    def counts(self) -> dict[str, int]:
        """The dispatcher's counters since this window opened."""
        return {k: getattr(self.disp, k) - self.base[k] for k in _COUNTS}


class _Update(threading.Thread):
    """One trainer update on its own thread (the loop keeps the fleet busy meanwhile)."""

    def __init__(self, loop: AsyncLoop, version: int, entries: list, batch: list) -> None:
        super().__init__(name=f"grpo-update-v{version}", daemon=True)
        self.loop, self.entries = loop, entries
        self.results = [m for _, members in batch for m in members]
        self.stats: dict = {}
        self.seconds = 0.0
        self.error: BaseException | None = None

    def run(self) -> None:
        t0 = time.perf_counter()
        try:
            self.stats = self.loop.trainer.update(self.results) if self.results else {}
        except BaseException as exc:  # noqa: BLE001 - re-raised on the loop's thread
            self.error = exc
        self.seconds = time.perf_counter() - t0
