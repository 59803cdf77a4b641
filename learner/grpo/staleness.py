"""Bounded staleness of asynchronous GRPO: which groups may start, which may be trained.

Versions are those stamped on each decision when an inference server served it
(``RolloutResult.policy_versions``), never the learner's version when a result arrives. With
``eta = learner.max_staleness`` and the learner at version ``v`` (the weights an update
starts from, its proximal policy), two rules hold:

- Admission: a group is trained by the update at ``v`` only if the oldest version among all
  its decisions is ``>= v - eta``; a group that fails it is discarded as too stale (counted,
  never trained). The check is made when a group enters an update, so a group that waited in
  the buffer across an update is checked again.
- Dispatch bound: a new group may start only while
  ``training + buffered + running < (eta + 1) B`` (``B`` = groups per update, ``training``
  = taken by the update in progress, until it is done, ``buffered`` = finished and
  admitted, not yet trained, ``running`` = dispatched, not finished). This is AReaL's rule
  (Fu et al. 2025, section 5.1: a rollout may start while
  ``accepted + running < (eta + v + 1) B``) with its running total of accepted groups
  written as ``v B + training + buffered`` (each update trains B; ``v`` moves only when
  an update is done, so the groups of the one in progress are still accepted ones): the
  same bound, but of what is in memory now, so a resume (nothing running, nothing
  buffered) restores it without a counter. At eta = 0 it is B: the synchronous loop.
  Without ``training``, an update that overlaps rollouts lets B more groups start at ``v``
  that only the update at ``v + 2`` can take: at eta = 1 about a third of the groups were
  discarded (``navrl bench learn --max-staleness 0,1``, 233 of 713).

Why the bound bounds staleness: a group dispatched at learner version ``u`` has at most
``(eta + 1) B - 1`` groups ahead of it in the system; if groups finish in the order they
start and updates take the oldest B buffered groups, it is in one of the next ``eta + 1``
updates, those at ``u .. u + eta``; once the servers hold ``u`` its decisions are served by
``u`` or newer, so they are at most ``eta`` versions old when trained. A group overtaken
(a slow worker, a re-dispatch) or served by a server that has not swapped yet can still be
older: the admission rule is the guarantee, the dispatch bound keeps such discards rare and
the work in flight bounded. At eta = 0 the admission rule is not applied: the synchronous
loop dispatches only after publishing, and a group a lagging server served by ``v - 1`` is
trained as today (its lag is the learner's ``version_lag``).

Pure bookkeeping (no clock, no zenoh): the learner loop calls it.

Offers:
    oldest_version, admissible, StalenessGate, staleness_metrics.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from rl_service.net.messages import RolloutResult

__all__ = ["StalenessGate", "admissible", "oldest_version", "staleness_metrics"]

BEHAVIOUR_KEYS = ("behaviour_weight_mean", "behaviour_weight_max", "behaviour_capped_fraction")


def oldest_version(members: Iterable[RolloutResult]) -> int:
    """The oldest policy version that served any decision of a group (its members' min)."""
    versions = [int(np.min(r.policy_versions)) for r in members]
    if not versions:
        raise ValueError("members: expected at least one result of the group, got none")
    return min(versions)


def admissible(oldest: int, version: int, max_staleness: int) -> bool:
    """Whether a group whose oldest decision is ``oldest`` may be trained at ``version``.

    ``oldest >= version - max_staleness``; always True at ``max_staleness == 0`` (the
    synchronous loop, see the module docstring).
    """
    if max_staleness < 0:
        raise ValueError(f"max_staleness: expected >= 0, got {max_staleness}")
    return max_staleness == 0 or oldest >= version - max_staleness


class StalenessGate:
    """The dispatch bound and the admission of groups at the learner's current version.

    Call sequence (one gate per run, groups named by job id)::

        while gate.can_dispatch():          # (eta + 1) B groups at most in memory
            gate.dispatched(job_id)
        gate.finished(job_id, oldest_version(members))   # admitted to the buffer, or not
        gate.lost(job_id)                   # dropped by the dispatcher: no result will come
        gate.rejected(job_id)               # finished, but the loop does not train it
        ids = gate.batch()                  # up to B buffered groups admitted at v, oldest
        ...update on ids...                 # finished first; too stale ones are discarded
        gate.updated()                      # v -> v + 1

    Args:
        max_staleness: eta (``learner.max_staleness``, policy versions).
        batch_groups: B, groups per update (``learner.grpo.batch_seeds``).
        version: The learner's version now (a resumed run's).
    """

    def __init__(self, max_staleness: int, batch_groups: int, version: int = 0) -> None:
        if max_staleness < 0:
            raise ValueError(f"max_staleness: expected >= 0, got {max_staleness}")
        if batch_groups < 1:
            raise ValueError(f"batch_groups: expected >= 1, got {batch_groups}")
        if version < 0:
            raise ValueError(f"version: expected >= 0, got {version}")
        self.eta, self.batch_groups, self.version = max_staleness, batch_groups, version
        self._running: set[str] = set()
        self._buffer: OrderedDict[str, int] = OrderedDict()  # job id -> oldest, finish order
        self.discarded = 0  # groups discarded as too stale, over the run
        self.discarded_now = 0  # of them, since the last update (for its metrics)
        self.training = 0  # groups taken by batch() whose update is not done yet

    @property
    def limit(self) -> int:
        """Most groups running plus buffered: ``(eta + 1) B``."""
        return (self.eta + 1) * self.batch_groups

    @property
    def running(self) -> int:
        """Groups dispatched and not finished."""
        return len(self._running)

    @property
    def buffered(self) -> int:
        """Groups finished and admitted, not yet trained."""
        return len(self._buffer)

    def capacity(self) -> int:
        """Groups that may start now (>= 0)."""
        return max(0, self.limit - self.training - self.running - self.buffered)

    def can_dispatch(self) -> bool:
        """Whether one more group may start now."""
        return self.capacity() > 0

    def dispatched(self, job_id: str) -> None:
        """A group started (its job was sent).

        Raises:
            RuntimeError: the bound has no room (the caller skipped :meth:`can_dispatch`).
            ValueError: the job is already running or buffered.
        """
        if job_id in self._running or job_id in self._buffer:
            raise ValueError(f"job_id: {job_id!r} already dispatched")
        if not self.can_dispatch():
            raise RuntimeError(
                f"dispatch over the staleness bound: {self.running} running + {self.buffered} "
                f"buffered >= (max_staleness + 1) x batch = {self.limit}"
            )
        self._running.add(job_id)

    def finished(self, job_id: str, oldest: int) -> bool:
        """A group's last member arrived; its oldest served version is ``oldest``.

        Returns:
            True: it waits in the buffer for an update; False: too stale for the current
            version already (discarded and counted).

        Raises:
            KeyError: the job is not running (never dispatched, or finished already).
        """
        if job_id not in self._running:
            raise KeyError(f"job_id: {job_id!r} is not running (never dispatched, or finished)")
        self._running.remove(job_id)
        if not admissible(oldest, self.version, self.eta):
            self._discard()
            return False
        self._buffer[job_id] = oldest
        return True

    def lost(self, job_id: str) -> None:
        """A running group will not finish (the dispatcher dropped its job): room again."""
        self._running.discard(job_id)

    def rejected(self, job_id: str) -> None:
        """A finished group the loop will not train (e.g. zero variance under refill)."""
        self._running.discard(job_id)
        self._buffer.pop(job_id, None)

    def batch(self, n: int | None = None) -> list[str]:
        """Up to ``n`` (default B) buffered groups for the update at the current version.

        Taken in the order they finished, after discarding (and counting) every buffered
        group that an update since its arrival has made too stale. The groups returned
        leave the buffer.
        """
        n = self.batch_groups if n is None else n
        self.purge()
        take = list(self._buffer)[:n]
        for job_id in take:
            del self._buffer[job_id]
        self.training += len(take)  # they hold their room until updated()
        return take

    def purge(self) -> list[str]:
        """Discard (and count) the buffered groups an update has made too stale; their ids.

        :meth:`batch` does it first; a loop that waits for ``B`` admissible groups calls it
        before it counts :attr:`buffered`.
        """
        gone = [j for j, old in self._buffer.items() if not admissible(old, self.version, self.eta)]
        for job_id in gone:
            del self._buffer[job_id]
            self._discard()
        return gone

    def updated(self) -> None:
        """The update at the current version is done: the learner is at ``version + 1``."""
        self.version += 1
        self.discarded_now = 0
        self.training = 0

    def _discard(self) -> None:
        self.discarded += 1
        self.discarded_now += 1


def staleness_metrics(
    trained: Sequence[RolloutResult],
    version: int,
    discarded: int = 0,
    update_stats: Mapping[str, float] | None = None,
) -> tuple[dict[str, float], list[int]]:
    """Staleness of one update's trained decisions, for ``metrics.jsonl`` and the status.

    The lag of a decision is ``version - policy_versions[t]``, the learner's version at the
    update (its proximal policy) minus the version that served it, over every decision of
    the trained episodes (each carries its episode's advantage; the kept subset is a random
    draw of them).

    Args:
        trained: The results of the groups the update trained.
        version: The learner's version the update started from.
        discarded: Groups discarded as too stale since the last update
            (:attr:`StalenessGate.discarded_now`).
        update_stats: The update's statistics (:meth:`GRPOTrainer.update`); its behaviour
            weight keys (mean, max before the cap, fraction capped) are copied through
            where present (an off-policy loss).

    Returns:
        ``(flat, histogram)``: ``staleness_mean``, ``staleness_max``,
        ``stale_groups_discarded`` (and the behaviour keys) as floats; ``histogram[k]`` is
        the count of trained decisions ``k`` versions old (``[]`` with none trained).

    Raises:
        ValueError: a decision served by a version newer than ``version``.
    """
    lags = (
        np.concatenate([version - np.asarray(r.policy_versions, np.int64) for r in trained])
        if trained
        else np.zeros(0, np.int64)
    )  # [D]
    if lags.size and lags.min() < 0:
        raise ValueError(
            f"policy_versions: expected <= the learner's version {version}, got "
            f"{version - int(lags.min())}"
        )
    hist = np.bincount(lags).tolist() if lags.size else []
    flat = {
        "staleness_mean": float(lags.mean()) if lags.size else 0.0,
        "staleness_max": float(lags.max()) if lags.size else 0.0,
        "stale_groups_discarded": float(discarded),
    }
    for k in BEHAVIOUR_KEYS:
        if update_stats is not None and k in update_stats:
            flat[k] = float(update_stats[k])
    return flat, hist
