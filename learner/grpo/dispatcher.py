"""Routing rollout jobs to simulator workers by scene hash, and making sure none is lost.

Rendezvous (highest-random-weight) hashing maps a scene hash to the live worker with the
highest ``sha256(worker | scene)``: all G rollouts of a seed go to the worker holding that
scene, and losing a worker moves only the scenes it held. The dispatcher tracks every
outstanding group member; a job whose worker vanishes, or that times out, is re-dispatched
(only its missing group members); a duplicate result (same job id, which names the
iteration, and group index; seed numbers repeat across task families) is ignored. A result
is taken only while its job is outstanding and that member still missing, so what a
dispatcher remembers is bounded by the jobs in flight, however many it has seen (the
asynchronous loop keeps one for a whole start); job ids are never reused.

Failures are told apart by whose fault they are (``JobFailure.cause``). A failure of the
seed itself (an unknown scene, a simulator error) or of the worker (another tokenizer, a
job over its bounds), and a timeout while inference servers were up, is a failed attempt:
the job goes to another live worker if there is one (the next in rendezvous order), and
after ``max_attempts`` it is dropped with the reason, so a job that always fails cannot
stall the iteration; only a job with a seed failure among them is ``reported`` (its seed
may be quarantined). An infrastructure failure (no inference server, a server error, a
timeout while no server was up) is no attempt: the job waits ``infra_backoff_s``, doubled
per retry up to ``infra_backoff_max_s``, and is sent again; after ``max_infra_retries`` it
is dropped, never reported. A job that waits for any worker at all waits without limit. A
worker that vanishes does not count against the job. Pure bookkeeping: the learner process
wires it to zenoh.

Offers:
    rendezvous_owner, Dispatcher, Assignment, DroppedJob.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, replace

from rl_service.net.messages import CAUSE_INFRA, CAUSE_SEED, JobFailure, RolloutJob, RolloutResult

__all__ = ["Assignment", "Dispatcher", "DroppedJob", "rendezvous_owner"]


def _weight(worker: str, scene_hash: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{worker}|{scene_hash}".encode()).digest()[:8], "big")


def rendezvous_owner(scene_hash: str, workers: set[str] | list[str]) -> str:
    """The live worker a scene hash belongs to (highest random weight)."""
    if not workers:
        raise LookupError("no live simulator workers")
    return max(sorted(workers), key=lambda w: _weight(w, scene_hash))


@dataclass(frozen=True)
class Assignment:
    """A job sent (or to send) to a worker."""

    worker: str
    job: RolloutJob


@dataclass(frozen=True)
class DroppedJob:
    """A job given up after ``max_attempts`` failed attempts; its missing members never run.

    ``reported`` is True when at least one attempt failed with a worker's report that the
    seed itself failed (an unknown scene, a simulator error: its seed should not be drawn
    again), rather than only by timeouts, worker refusals or infrastructure failures.
    """

    job: RolloutJob
    reason: str
    reported: bool


class Dispatcher:
    """Outstanding jobs of the current iteration.

    Args:
        timeout_s: A job not finished this long after dispatch is sent again.
        clock: Time source (injectable for tests).
        max_attempts: Failed attempts (seed and worker failures, timeouts while servers were
            up) after which a job is dropped.
        infra_backoff_s: Wait before a job's first resend after an infrastructure failure,
            seconds; doubled per retry.
        infra_backoff_max_s: Longest such wait, seconds.
        max_infra_retries: Infrastructure retries after which a job is dropped (unreported).
    """

    def __init__(
        self,
        timeout_s: float = 120.0,
        clock=time.monotonic,
        max_attempts: int = 3,
        infra_backoff_s: float = 2.0,
        infra_backoff_max_s: float = 60.0,
        max_infra_retries: int = 30,
    ):
        if max_attempts < 1:
            raise ValueError(f"max_attempts: expected >= 1, got {max_attempts}")
        if not 0 < infra_backoff_s <= infra_backoff_max_s:
            raise ValueError(
                f"infra_backoff_s: expected 0 < infra_backoff_s <= infra_backoff_max_s, got "
                f"{infra_backoff_s} and {infra_backoff_max_s}"
            )
        self.timeout_s, self.clock, self.max_attempts = timeout_s, clock, max_attempts
        self.infra_backoff_s, self.infra_backoff_max_s = infra_backoff_s, infra_backoff_max_s
        self.max_infra_retries = max_infra_retries
        self._retry_at: dict[str, float] = {}  # job id -> when its infrastructure wait ends
        self._infra: dict[str, list[str]] = {}  # job id -> its infrastructure failures
        self._last_down: float | None = None  # the last time no inference server was up
        self.infra_failures = 0  # reported infrastructure failures and timeouts in an outage
        self.infra_waits = 0  # timeouts of jobs that had no worker to go to
        self.workers: set[str] = set()
        self._jobs: dict[str, RolloutJob] = {}  # job id -> job (with its missing members)
        self._owner: dict[str, str] = {}
        self._sent_at: dict[str, float] = {}
        self._failed: dict[str, list[str]] = {}  # job id -> why each failed attempt failed
        self._reported: set[str] = set()  # jobs with at least one worker-reported failure
        self._avoid: dict[str, set[str]] = {}  # job id -> workers it failed on
        self.dropped: dict[str, DroppedJob] = {}
        self.redispatches = 0
        self.duplicates = 0
        self.failures = 0
        self.invalid = 0

    # --- membership ------------------------------------------------------------------------

    def worker_joined(self, *workers: str) -> list[Assignment]:
        """Workers became members; jobs waiting for any worker are sent now.

        Pass every worker that appeared together in one call: the waiting jobs are routed
        over all of them, not all sent to the first. Jobs in an infrastructure backoff
        keep waiting for it.
        """
        self.workers.update(workers)
        waiting = [j for j, w in self._owner.items() if w == "" and j not in self._retry_at]
        return [self._send(self._jobs[j]) for j in waiting]

    def servers_up(self, up: bool) -> None:
        """Whether any inference server is a member now (call it as often as jobs are checked).

        A job that times out after an instant with none up timed out on the infrastructure.
        """
        if not up:
            self._last_down = self.clock()

    def worker_lost(self, worker: str) -> list[Assignment]:
        """A liveliness token vanished: re-dispatch its unfinished jobs to the new owners."""
        self.workers.discard(worker)
        lost = [j for j, w in self._owner.items() if w == worker]
        return [self._send(self._jobs[j], again=True) for j in lost]

    # --- jobs ----------------------------------------------------------------------------

    def submit(self, jobs: list[RolloutJob]) -> list[Assignment]:
        """Queue the jobs of an iteration and assign them."""
        out = []
        for job in jobs:
            if job.job_id in self._jobs:
                raise ValueError(f"job_id: {job.job_id!r} already submitted")
            self._jobs[job.job_id] = job
            self._failed[job.job_id], self._avoid[job.job_id] = [], set()
            self._infra[job.job_id] = []
            out.append(self._send(job))
        return out

    def on_result(self, result: RolloutResult) -> bool:
        """Record a result; False for a duplicate (ignored) or a result of no known job.

        A job keeps only its missing members (by job id and group index: seeds repeat
        across task families) and is forgotten once none is missing or it is dropped, so a
        second result of a member, in flight or after its job, is refused without a record
        of every member ever returned.
        """
        job = self._jobs.get(result.job_id)
        if job is None or result.group_index not in job.group_indices:
            self.duplicates += 1
            return False
        missing = tuple(g for g in job.group_indices if g != result.group_index)
        if missing:
            self._jobs[job.job_id] = replace(job, group_indices=missing)
        else:
            self._forget(job.job_id)
        return True

    def on_failure(self, failure: JobFailure) -> list[Assignment]:
        """A worker could not run a job: by its cause, a failed attempt or an infra retry.

        A seed or worker failure sends the job elsewhere (dropped after max_attempts; a
        seed failure marks it reported); an infrastructure failure resends it after the
        backoff. A report about a job that is finished, dropped, or now assigned to another
        worker (a stale attempt) changes nothing.
        """
        j = failure.job_id
        if j not in self._jobs or self._owner.get(j) != failure.worker_id:
            return []
        why = f"{failure.worker_id}: {failure.error}"
        if failure.cause == CAUSE_INFRA:
            return self._infra_retry(j, why)
        self.failures += 1
        if failure.cause == CAUSE_SEED:
            self._reported.add(j)
        return self._failed_attempt(j, why)

    def job(self, job_id: str) -> RolloutJob | None:
        """The outstanding job (with its missing members), None when finished or unknown."""
        return self._jobs.get(job_id)

    def on_invalid(self, result: RolloutResult, why: str) -> list[Assignment]:
        """A result that failed its checks (:func:`learner.grpo.validate.check_result`).

        A failed attempt of its job, sent elsewhere as after a timeout; not a reported
        failure, so the seed is not quarantined for it (a worker's bug or a forgery is not
        the seed's fault). A result about a job assigned to another worker changes nothing.
        """
        self.invalid += 1
        j = result.job_id
        if j not in self._jobs or self._owner.get(j) != result.worker_id:
            return []
        return self._failed_attempt(j, f"{result.worker_id}: invalid result: {why}")

    def check_timeouts(self) -> list[Assignment]:
        """Resend jobs whose backoff ended, and jobs older than the timeout.

        A timeout while inference servers were up is a failed attempt; one after an instant
        with none up (:meth:`servers_up`) is an infrastructure retry; a job that waits for
        any worker at all keeps waiting.
        """
        now = self.clock()
        out = []
        for j in [j for j, t in self._retry_at.items() if t <= now]:
            del self._retry_at[j]
            out.append(self._send(self._jobs[j], again=True))
        late = [j for j, t in self._sent_at.items() if now - t > self.timeout_s]
        for j in late:
            worker = self._owner[j]
            if not worker:  # nobody to send it to: no attempt, it waits for a worker
                self._sent_at[j] = now
                self.infra_waits += 1
                continue
            why = f"{worker}: no result within {self.timeout_s:g} s"
            if self._last_down is not None and self._last_down >= self._sent_at[j]:
                out += self._infra_retry(j, why + " while no inference server was up")
            else:
                out += self._failed_attempt(j, why)
        return out

    @property
    def outstanding(self) -> int:
        """Group members not yet returned."""
        return sum(len(j.group_indices) for j in self._jobs.values())

    def owner_of(self, job_id: str) -> str:
        """The worker a job is assigned to ("" while no worker is alive)."""
        return self._owner[job_id]

    def _failed_attempt(self, job_id: str, why: str) -> list[Assignment]:
        self._failed[job_id].append(why)
        if self._owner[job_id]:
            self._avoid[job_id].add(self._owner[job_id])
        if len(self._failed[job_id]) < self.max_attempts:
            return [self._send(self._jobs[job_id], again=True)]
        n = len(self._failed[job_id])
        self.dropped[job_id] = DroppedJob(
            self._jobs[job_id],
            f"{n} failed attempt{'s' * (n > 1)}: " + "; ".join(self._failed[job_id]),
            job_id in self._reported,
        )
        self._forget(job_id)
        return []

    def _infra_retry(self, job_id: str, why: str) -> list[Assignment]:
        """An infrastructure failure: the job waits out the backoff (no attempt of the seed)."""
        self.infra_failures += 1
        tries = self._infra[job_id]
        tries.append(why)
        if len(tries) > self.max_infra_retries:
            self.dropped[job_id] = DroppedJob(
                self._jobs[job_id],
                f"{len(tries)} infrastructure failures (never the seed's): {tries[-1]}",
                False,
            )
            self._forget(job_id)
            return []
        wait = min(self.infra_backoff_max_s, self.infra_backoff_s * 2 ** (len(tries) - 1))
        self._owner[job_id] = ""
        self._sent_at.pop(job_id, None)
        self._retry_at[job_id] = self.clock() + wait
        return []

    @property
    def backing_off(self) -> int:
        """Jobs waiting out an infrastructure backoff."""
        return len(self._retry_at)

    def _forget(self, job_id: str) -> None:
        tables = (self._jobs, self._owner, self._sent_at, self._failed, self._avoid)
        for table in (*tables, self._retry_at, self._infra):
            table.pop(job_id, None)
        self._reported.discard(job_id)  # read when it is dropped, which came first

    def _send(self, job: RolloutJob, again: bool = False) -> Assignment:
        if again:
            self.redispatches += 1
        # the scene's owner, unless the job failed there: then the next live worker in
        # rendezvous order (a fresh start on another scene beats a third failure)
        fresh = self.workers - self._avoid[job.job_id]
        pick = fresh or self.workers
        worker = rendezvous_owner(job.scene_hash, pick) if pick else ""
        self._owner[job.job_id] = worker
        self._sent_at[job.job_id] = self.clock()
        return Assignment(worker, job)
