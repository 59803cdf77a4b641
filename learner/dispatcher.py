"""Routing rollout jobs to simulator workers by scene hash, and making sure none is lost.

Rendezvous (highest-random-weight) hashing maps a scene hash to the live worker with the
highest ``sha256(worker | scene)``: all G rollouts of a seed go to the worker holding that
scene, and losing a worker moves only the scenes it held. The dispatcher tracks every
outstanding group member; a job whose worker's liveliness token vanishes, or that times out,
is re-dispatched (only its missing group members); a duplicate result (same iteration, seed
and group index) is ignored. Pure bookkeeping: the learner process wires it to zenoh.

Offers:
    rendezvous_owner, Dispatcher, Assignment.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, replace

from rl_service.messages import RolloutJob, RolloutResult

__all__ = ["Assignment", "Dispatcher", "rendezvous_owner"]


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


class Dispatcher:
    """Outstanding jobs of the current iteration.

    Args:
        timeout_s: A job not finished this long after dispatch is sent again.
        clock: Time source (injectable for tests).
    """

    def __init__(self, timeout_s: float = 120.0, clock=time.monotonic) -> None:
        self.timeout_s, self.clock = timeout_s, clock
        self.workers: set[str] = set()
        self._jobs: dict[str, RolloutJob] = {}  # job id -> job (with its missing members)
        self._owner: dict[str, str] = {}
        self._sent_at: dict[str, float] = {}
        self._done: set[tuple[int, int, int]] = set()
        self._attempt: dict[str, int] = {}
        self.redispatches = 0
        self.duplicates = 0

    # --- membership ------------------------------------------------------------------------

    def worker_joined(self, worker: str) -> list[Assignment]:
        """A liveliness token appeared; jobs waiting for any worker are sent now."""
        self.workers.add(worker)
        waiting = [j for j, w in self._owner.items() if w == ""]
        return [self._send(self._jobs[j]) for j in waiting]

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
            self._attempt[job.job_id] = 0
            out.append(self._send(job))
        return out

    def on_result(self, result: RolloutResult) -> bool:
        """Record a result; False for a duplicate (ignored) or a result of no known job."""
        key = (result.iteration, result.seed, result.group_index)
        if key in self._done:
            self.duplicates += 1
            return False
        job = self._jobs.get(result.job_id)
        if job is None or result.group_index not in job.group_indices:
            self.duplicates += 1
            return False
        self._done.add(key)
        missing = tuple(g for g in job.group_indices if g != result.group_index)
        if missing:
            self._jobs[job.job_id] = replace(job, group_indices=missing)
        else:
            for table in (self._jobs, self._owner, self._sent_at):
                table.pop(job.job_id, None)
        return True

    def check_timeouts(self) -> list[Assignment]:
        """Re-dispatch jobs older than the timeout."""
        now = self.clock()
        late = [j for j, t in self._sent_at.items() if now - t > self.timeout_s]
        return [self._send(self._jobs[j], again=True) for j in late]

    @property
    def outstanding(self) -> int:
        """Group members not yet returned."""
        return sum(len(j.group_indices) for j in self._jobs.values())

    def owner_of(self, job_id: str) -> str:
        """The worker a job is assigned to ("" while no worker is alive)."""
        return self._owner[job_id]

    def _send(self, job: RolloutJob, again: bool = False) -> Assignment:
        if again:
            self.redispatches += 1
            self._attempt[job.job_id] += 1
        worker = rendezvous_owner(job.scene_hash, self.workers) if self.workers else ""
        self._owner[job.job_id] = worker
        self._sent_at[job.job_id] = self.clock()
        return Assignment(worker, job)
