"""Which signed weight chunks an inference server takes, assembled into a version to swap in.

:class:`WeightIntake` verifies each chunk on arrival (the learner's signature first, then
the bounds of :class:`~rl_service.net.weights.WeightAssembler`), refuses chunks of another
run or an older epoch than the one followed (:meth:`WeightIntake.follow`, from the
learner's signed announcement) and chunks below the :class:`~inference_server.weights.
VersionFloor`, and holds the newest complete version until the server swaps it in
(:meth:`WeightIntake.due`, after ``swap_delay_s``). A newer epoch of the followed run is
taken at once (a restarted learner republishes) and starts a fresh assembly. Loading the
payload into the model is the service's (:meth:`inference_server.service.InferenceService.
apply_pending_weights`), which tells the intake what it serves (:meth:`WeightIntake.served`)
and raises the floor.

Call sequence (the service's; the verifier thread offers, the serving loop swaps)::

    intake.follow(run_id, epoch)          # on each announcement
    if intake.offer(chunk): ...           # a version is complete and pending
    pending = intake.due()                # between batches: (run, epoch, version, payload)
    intake.served(run, epoch)             # after it loaded (then the service raises the floor)

Offers:
    WeightIntake.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from inference_server.admission import ServiceLimits
from inference_server.weights import VersionFloor
from rl_service.net.messages import MessageError, WeightChunk
from rl_service.net.signing import LearnerVerifier
from rl_service.net.weights import WeightAssembler, verify_chunk

__all__ = ["WeightIntake"]


class WeightIntake:
    """The weight chunks a server takes, and the version waiting to be swapped in.

    Thread-safe: chunks are offered from the verifier thread, versions taken between
    batches. Counters go to ``stats`` (the service's
    :class:`~inference_server.service.ServiceStats`), one line per refusal to ``log``.

    Args:
        verifier: The learner's public key (None: every chunk is rejected).
        limits: The bounds on weight chunks.
        stats: The counters to count in.
        floor: The oldest weights taken.
        clock: Seconds of a monotonic clock.
        log: ``log(reason, line)`` for each refused chunk.
        swap_delay_s: Seconds a verified version waits before :meth:`due` hands it over.
    """

    def __init__(
        self,
        verifier: LearnerVerifier | None,
        limits: ServiceLimits,
        stats,
        floor: VersionFloor,
        clock: Callable[[], float],
        log: Callable[[str, str], object],
        swap_delay_s: float = 0.0,
    ) -> None:
        if not swap_delay_s >= 0:
            raise ValueError(f"swap_delay_s: expected >= 0 seconds, got {swap_delay_s}")
        self._verifier, self.limits, self.stats = verifier, limits, stats
        self.floor, self.clock, self.log, self.swap_delay_s = floor, clock, log, swap_delay_s
        self.assembler = self._new_assembler()
        self._pending: tuple[str, int, int, bytes] | None = None  # run, epoch, version, bytes
        self._pending_since = 0.0  # clock() when the pending version was verified
        self.lock = threading.Lock()  # chunks may be offered from another thread
        self.served_run, self.served_epoch = "", 0  # of the weights served ("": a checkpoint's)
        self._scope: tuple[str, int] | None = None  # (run, epoch) the assembler collects
        self.target: tuple[str, int] | None = None  # the learner's current (run, epoch)

    def _new_assembler(self) -> WeightAssembler | None:
        if self._verifier is None:
            return None
        return WeightAssembler(
            self._verifier,
            max_chunk_bytes=self.limits.max_weight_chunk_bytes,
            max_chunks=self.limits.max_weight_chunks_in_flight,
            max_pending=self.limits.max_weight_versions_in_flight,
        )

    @property
    def evictions(self) -> int:
        """Unfinished weight versions dropped to make room for another."""
        return self.assembler.evicted if self.assembler is not None else 0

    def reject(self, reason: str) -> None:
        """Count a weight chunk refused before it reached :meth:`offer` (undecodable)."""
        with self.lock:
            self.stats.weight_rejections += 1
            self.stats.last_error = f"weight update rejected: {reason}"[:300]
        self.log("undecodable weight chunk", f"weight update rejected: {reason}"[:300])

    def follow(self, run_id: str, epoch: int) -> None:
        """Follow the learner's current (run, epoch) (from its signed announcement).

        Chunks of another run or an older epoch are refused from now on; a verified version
        of another scope that waits to be applied is dropped.
        """
        with self.lock:
            if self.target == (run_id, epoch):
                return
            self.target = (run_id, epoch)
            if self._pending is not None and self._pending[:2] != self.target:
                self._pending = None

    def refusal(self, run_id: str, epoch: int) -> str:
        """Why weights of (run_id, epoch) are refused, or "" when they may be taken."""
        ref = self.target or ((self.served_run, self.served_epoch) if self.served_run else None)
        if ref is None or (run_id, epoch) == ref:
            return ""
        what = "the learner's current" if self.target else "the served"
        if run_id != ref[0]:
            if self.target is None:
                return ""  # no learner to follow yet: a new run's weights are taken
            return f"expected weights of {what} run {ref[0]!r}, got run {run_id!r}"
        if epoch < ref[1]:
            return (
                f"expected epoch >= {ref[1]} ({what} one) of run {run_id!r}, got an older "
                f"epoch {epoch}"
            )
        return ""  # a newer epoch of the run: the learner restarted and republishes

    def offer(self, chunk: WeightChunk) -> bool:
        """Feed a weight chunk; True when a complete, verified version is pending.

        Each chunk is verified on arrival; one that fails verification or a bound is
        counted as a rejection (and reported on status), and nothing of it is kept. A
        signed chunk of another run or an older epoch than followed is counted in
        ``weight_stale``, one below the floor in ``weight_below_floor``; a newer epoch of
        the run starts a fresh assembly.
        """
        if self.assembler is None:
            self.reject("this server has no learner public key")
            return False
        with self.lock:
            try:
                verify_chunk(chunk, self._verifier)  # the learner's, before anything else
                why = self.refusal(chunk.run_id, chunk.epoch)
                if why:
                    self.stats.weight_stale += 1
                    self.stats.last_error = f"weight update refused: {why}"[:300]
                    self.log("stale weights", self.stats.last_error)
                    return False
                why = self.floor.refusal(chunk.run_id, chunk.epoch, chunk.version)
                if why:  # genuine but old: a replay, or a republish overtaken by a newer one
                    self.stats.weight_below_floor += 1
                    self.stats.last_error = f"weight update refused: {why}"[:300]
                    self.log("weights below the version floor", self.stats.last_error)
                    return False
                scope = (chunk.run_id, chunk.epoch)
                if scope != self._scope:  # a new run or epoch: its versions start afresh
                    self._scope, self.assembler = scope, self._new_assembler()
                payload = self.assembler.add(chunk)
            except MessageError as exc:
                self.stats.weight_rejections += 1
                self.stats.last_error = f"weight update rejected: {exc}"[:300]
                self.log(f"rejected weight chunk ({exc.field})", self.stats.last_error)
                return False
            if payload is None:
                return False
            self._pending = (chunk.run_id, chunk.epoch, chunk.version, payload)
            self._pending_since = self.clock()
            return True

    def due(self) -> tuple[str, int, int, bytes] | None:
        """The pending version, handed over once (None: none, or its delay not yet over).

        ``(run_id, epoch, version, payload)``; one that fell below the floor while it
        waited (a newer version was served first) is counted in ``weight_below_floor`` and
        dropped.
        """
        with self.lock:
            if self._pending is None:
                return None
            if self.clock() - self._pending_since < self.swap_delay_s:
                return None  # a slow load (swap_delay_s): the old weights serve meanwhile
            pending, self._pending = self._pending, None
        why = self.floor.refusal(*pending[:3])  # a newer one may have come first
        if why:
            self.stats.weight_below_floor += 1
            self.stats.last_error = f"weight update refused: {why}"[:300]
            return None
        return pending

    def served(self, run_id: str, epoch: int) -> None:
        """Record the (run, epoch) of the weights just swapped in (it scopes later chunks)."""
        with self.lock:
            self.served_run, self.served_epoch = run_id, epoch
