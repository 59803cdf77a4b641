"""The learner's fleet I/O: membership, jobs out, results in, weights and status out.

:class:`Fleet` holds the learner's side of the session: the memberships of simulator
workers and inference servers (members once their signed announcements arrive,
:mod:`rl_service.net.membership`), the subscriptions to results and failures (callbacks only
check and enqueue), and :meth:`Fleet.collect`, which runs one batch of jobs to completion
through a fresh :class:`~learner.grpo.dispatcher.Dispatcher` once the servers serve the
jobs' version (the synchronous loop: every decision it trains is of the current version, see
:meth:`Fleet.collect`). :func:`publish_weights` sends
the policy as weight chunks of its run and epoch signed with the learner's own key pair
(:mod:`rl_service.net.signing`; jobs are signed with it too), :func:`publish_status` one
status record. Every message is sealed and opened under the fleet key
(:mod:`rl_service.net.envelope`). The iteration loop that drives them is
:mod:`learner.grpo.process`.

Offers:
    Fleet, Pump, publish_weights, publish_status, weights_payload.
"""

from __future__ import annotations

import dataclasses
import queue
import sys
import threading
import time

from learner.grpo.dispatcher import Dispatcher
from learner.grpo.validate import check_result
from rl_service.config import NavrlConfig
from rl_service.net.envelope import FleetAuth
from rl_service.net.keys import ROLE_INFER, ROLE_LEARNER, ROLE_SIM_WORKER, Keys
from rl_service.net.membership import Membership
from rl_service.net.messages import (
    CAUSE_INFRA,
    JobFailure,
    MessageError,
    RolloutResult,
    StatusRecord,
    decode,
)
from rl_service.net.signing import LearnerSigner, sign_job
from rl_service.net.transport import put_message, subscribe
from rl_service.net.weights import split_weights
from rl_service.policy import publishable
from rl_service.runtime.ratelog import RateLimitedLog
from rl_service.tokens.vocab import Vocabulary

__all__ = ["Fleet", "Pump", "publish_status", "publish_weights", "weights_payload"]


def weights_payload(policy) -> bytes:
    """The policy's publishable tensors as safetensors bytes (with LoRA: the adapters only)."""
    from safetensors.torch import save

    return save(publishable(policy))  # with LoRA: the adapter tensors only


def publish_weights(
    session, keys: Keys, auth, policy, version: int, signer: LearnerSigner, run_id: str, epoch: int
) -> None:
    """Send ``policy`` as ``version`` of ``run_id``, ``epoch``: chunks signed by ``signer``."""
    payload = weights_payload(policy)
    for chunk in split_weights(payload, version, signer, run_id=run_id, epoch=epoch):
        put_message(session, keys.weights(), chunk, auth)


def _log(line: str) -> None:
    print(f"navrl learner: {line}", file=sys.stderr, flush=True)


_limited = RateLimitedLog(_log)  # refused / malformed messages: one line per reason per 10 s


def publish_status(fleet: Fleet, learner_id: str, seq: int, record: dict, run_id: str) -> None:
    """One status record of the learner: an iteration's numbers and the fleet's counts."""
    put_message(
        fleet.session,
        fleet.keys.status(ROLE_LEARNER, learner_id),
        StatusRecord(
            role=ROLE_LEARNER,
            process_id=learner_id,
            seq=seq,
            time=time.time(),
            metrics={
                **{k: v for k, v in record.items() if isinstance(v, int | float)},
                "run_id": run_id,
                "workers": len(fleet.workers.members()),
                "unannounced_workers": fleet.workers.unannounced,
                "infer_servers": len(fleet.servers.members()),
                "refused_results": fleet.refused,
                "membership_entries": fleet.workers.table_entries + fleet.servers.table_entries,
                "replay_guard_entries": fleet.auth.replay_entries if fleet.auth else 0,
                **(fleet.auth.stats.metrics() if fleet.auth is not None else {}),
            },
        ),
        fleet.auth,
    )


class Fleet:
    """The learner's side of the fleet: membership, job dispatch and the results coming back.

    Callbacks only check and enqueue; :meth:`collect` runs one batch of jobs to completion
    (or until ``stop``) through a fresh :class:`Dispatcher`, sending each job, signed by
    ``signer`` (the learner's key pair), to the announced worker that owns its scene, and
    republishing the weights (``republish``) to
    announced servers that serve others.
    """

    def __init__(
        self,
        session,
        keys: Keys,
        cfg: NavrlConfig,
        stop: threading.Event,
        auth: FleetAuth | None,
        current=lambda: ("", 0, 0),
        republish=lambda: None,
        signer: LearnerSigner | None = None,
    ) -> None:
        self.session, self.keys, self.cfg, self.stop, self.auth = session, keys, cfg, stop, auth
        self.signer = signer  # None: jobs go unsigned (workers without the public key only)
        self.current, self.republish = current, republish
        self.results: queue.Queue = queue.Queue()  # (message class, opened) from the fleet
        timeout = cfg.transport.member_timeout_s

        def log(line: str) -> None:
            print(f"navrl learner: {line}", file=sys.stderr, flush=True)

        self.workers = Membership(keys, ROLE_SIM_WORKER, timeout, log=log)
        self.servers = Membership(keys, ROLE_INFER, timeout, log=log)
        self.vocab = Vocabulary.from_config(cfg.tokens)
        self.image_hw = (cfg.sim.image_height, cfg.sim.image_width)
        self.max_steps = cfg.sim.max_steps
        self.refused = 0  # opened results / failures that named another sender
        self.stale_refused = 0  # results of collect() with decisions older than their job's
        self.swap_wait_s = 0.0  # seconds collect() waited for servers to swap, over the start
        self._published = time.monotonic()
        self.workers.attach(session, auth)
        self.servers.attach(session, auth)
        for topic, cls in ((keys.results(), RolloutResult), (keys.failures(), JobFailure)):
            subscribe(session, topic, auth, lambda o, cls=cls: self.results.put((cls, o)))

    def settle(self, grace_s: float) -> None:
        """Wait (at most ``grace_s``) until workers are members and every token announced.

        Called once at start, so the first jobs are routed over all the workers already
        up, not all sent to the first one whose announcement happened to arrive; a token
        that never announces (a fake), or no worker at all, costs this wait once.
        """
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline and not self.stop.is_set():
            if self.workers.members() and not self.workers.unannounced:
                return
            time.sleep(0.05)

    def published(self) -> None:
        """The weights went out now (the republish timer starts over)."""
        self._published = time.monotonic()

    def _check_servers(self) -> None:
        """Republish when an announced server serves another (run, epoch, version)."""
        if time.monotonic() - self._published < self.cfg.learner.republish_every_s:
            return
        want = self.current()
        for sid in self.servers.members():
            ann = self.servers.announcement(sid)
            if ann is not None and (ann.run_id, ann.epoch, ann.policy_version) != want:
                self.republish()
                self.published()
                return

    def served_versions(self) -> list[int]:
        """Versions the announced servers serve, of those that serve this run and epoch."""
        run_id, epoch, _ = self.current()
        out = []
        for sid in self.servers.members():
            ann = self.servers.announcement(sid)
            if ann is not None and (ann.run_id, ann.epoch) == (run_id, epoch):
                out.append(int(ann.policy_version))
        return out

    def lagging_servers(self, version: int) -> dict[str, int]:
        """Announced servers of this run and epoch that serve an older version than ``version``.

        Servers of another run or epoch are left out: no worker queries them for this run's
        jobs (until the republish brings them this epoch's current weights).
        """
        run_id, epoch, _ = self.current()
        out = {}
        for sid in sorted(self.servers.members()):
            ann = self.servers.announcement(sid)
            if ann is not None and (ann.run_id, ann.epoch) == (run_id, epoch):
                if int(ann.policy_version) < version:
                    out[sid] = int(ann.policy_version)
        return out

    def swap_timeout_s(self) -> float:
        """Longest :meth:`await_servers` waits: a member timeout and two announcements.

        By then a server either announced the new version (it swaps between batches and
        announces at once), or stopped announcing and is no member (stopped, killed, cut
        off), or is alive and stays behind (it cannot load the weights, or missed them: the
        republish's business, and :meth:`collect` refuses what it serves).
        """
        t = self.cfg.transport
        return t.member_timeout_s + 2 * t.announce_every_s

    def await_servers(self, version: int, timeout_s: float | None = None) -> float:
        """Wait until no announced server of this run and epoch serves below ``version``.

        Bounded by ``timeout_s`` (default :meth:`swap_timeout_s`) and ``stop``; meanwhile a
        lagging server is republished to (``learner.republish_every_s``). On the timeout a
        log line names each lagging server and the version it serves, and the jobs go out
        anyway (:meth:`collect` refuses results of older decisions). Returns the seconds
        waited (also added to ``swap_wait_s``).
        """
        timeout_s = self.swap_timeout_s() if timeout_s is None else timeout_s
        t0 = time.monotonic()
        while (lagging := self.lagging_servers(version)) and not self.stop.is_set():
            if time.monotonic() - t0 >= timeout_s:
                names = ", ".join(f"{s} (v{v})" for s, v in lagging.items())
                many = len(lagging) > 1
                _log(
                    f"inference server{'s' * many} {names} still announce{'s' * (not many)} an "
                    f"older version than v{version} {timeout_s:g} s after it was published; "
                    f"sending the jobs of v{version} anyway: results with decisions older than "
                    f"v{version} are refused and run again"
                )
                break
            self._check_servers()
            time.sleep(0.02)
        waited = time.monotonic() - t0
        self.swap_wait_s += waited
        return waited

    def seal(self, jobs: list) -> list:
        """The jobs bound to the run and epoch served now (only their weights may act)."""
        run_id, epoch, _ = self.current()
        if run_id:  # only weights of this run and epoch may act in these rollouts
            jobs = [dataclasses.replace(j, run_id=run_id, epoch=epoch) for j in jobs]
        return jobs

    def collect(self, jobs: list, it: int) -> tuple[list[RolloutResult], Dispatcher]:
        """Run ``jobs`` of iteration ``it``; returns the results of complete groups only.

        The synchronous loop's collect (``learner.max_staleness`` 0): every decision of a
        result it returns was served by the jobs' ``policy_version`` (the current one). The
        jobs go out once the servers announce that version (:meth:`await_servers`, bounded),
        and a result with an older decision (a server that swapped late: stopped, or cut
        off, while the weights went out) is refused and its job run again as an
        infrastructure failure (backoff, never an attempt of the seed).
        """
        if jobs:
            self.await_servers(max(j.policy_version for j in jobs))
        disp = self.dispatcher()
        pump = Pump(disp, list(disp.submit(self.seal(jobs))))
        while disp.outstanding and not self.stop.is_set():
            self.step(pump, lambda msg: msg.iteration == it, require_version=True)
        return [r for r in pump.got if r.job_id not in disp.dropped], disp  # no partial groups

    def dispatcher(self) -> Dispatcher:
        """A fresh dispatcher with the learner's job timeout, attempts and backoffs."""
        lc = self.cfg.learner
        return Dispatcher(
            lc.job_timeout_s,
            max_attempts=lc.max_job_attempts,
            infra_backoff_s=lc.infra_backoff_s,
            infra_backoff_max_s=lc.infra_backoff_max_s,
            max_infra_retries=lc.max_infra_retries,
        )

    def step(self, pump: Pump, accept, wait_s: float = 0.2, require_version: bool = False) -> None:
        """One round: membership changes, jobs out, at most one message in, timeouts.

        Args:
            pump: The dispatcher and its unsent assignments and accepted results.
            accept: ``accept(msg) -> bool``: False for a message of another iteration
                (the synchronous loop's late results), which is ignored.
            wait_s: Longest wait for a message, seconds.
            require_version: Refuse a result whose oldest decision is older than its job's
                ``policy_version`` (counted in ``stale_refused``, the job run again as an
                infrastructure failure); the asynchronous loop's staleness gate judges
                those itself.
        """
        disp = pump.disp
        live = self.workers.generations()  # membership first: assignments go to members
        for wid in sorted(disp.workers):  # at once: a restarted worker lost its queue
            if live.get(wid) != pump.known.get(wid):
                pump.pending += disp.worker_lost(wid)
                pump.known.pop(wid, None)
        if set(live) - disp.workers:  # all newcomers at once: waiting jobs meet owners
            new = sorted(set(live) - disp.workers)
            pump.known.update({w: live[w] for w in new})
            pump.pending += disp.worker_joined(*new)
        disp.servers_up(bool(self.servers.members()))
        self._check_servers()
        for a in [a for a in pump.pending if a.worker]:
            job = a.job if self.signer is None else sign_job(a.job, self.signer)
            put_message(self.session, self.keys.jobs(a.worker), job, self.auth)
        pump.pending = [a for a in pump.pending if not a.worker]
        try:
            cls, opened = self.results.get(timeout=wait_s)
            msg = decode(opened.body, cls)
            if opened.sender and opened.sender != f"{ROLE_SIM_WORKER}/{msg.worker_id}":
                self.refused += 1  # a key holder's bug: a message naming another worker
                _limited(f"wrong-sender {msg.KIND}", f"refused a {msg.KIND} of job {msg.job_id} "
                         f"naming worker {msg.worker_id}, sealed by {opened.sender}")  # fmt: skip
            elif not accept(msg):
                pass  # a late message of an earlier iteration
            elif isinstance(msg, JobFailure):
                pump.pending += disp.on_failure(msg)
            elif (job := disp.job(msg.job_id)) is not None and (
                why := check_result(msg, job, self.vocab, self.image_hw, self.max_steps)
            ):
                _limited("invalid result", f"{msg.job_id}: {why}")
                pump.pending += disp.on_invalid(msg, why)
            elif job is not None and require_version and (old := _oldest(msg)) < job.policy_version:
                self.stale_refused += 1
                why = (
                    f"decisions served by v{old}, older than the job's v{job.policy_version} "
                    "(an inference server that swapped late)"
                )
                _limited(
                    "stale result",
                    f"refused a result of job {msg.job_id} group {msg.group_index} from "
                    f"{opened.sender}: {why}; the job runs again",
                )
                failure = JobFailure(
                    msg.job_id, msg.iteration, msg.seed, msg.worker_id, why, CAUSE_INFRA
                )
                pump.pending += disp.on_failure(failure)  # a retry with backoff, no attempt
            elif disp.on_result(msg):
                pump.got.append(msg)
            else:
                _limited("ignored result", f"ignored a result of job {msg.job_id} group "
                         f"{msg.group_index} from {opened.sender}: a duplicate, or no job of "
                         "this iteration")  # fmt: skip
        except queue.Empty:
            pass
        except MessageError as exc:  # dropped; its job times out and runs again
            _limited(
                f"malformed {cls.KIND} ({exc.field})",
                f"dropped a malformed {cls.KIND} from {opened.sender}: {exc}"[:500],
            )
        pump.pending += disp.check_timeouts()


def _oldest(result: RolloutResult) -> int:
    """The oldest policy version among a result's decisions (none: a version no job exceeds)."""
    v = result.policy_versions
    return int(v.min()) if v.size else 2**62


@dataclasses.dataclass
class Pump:
    """A dispatcher driven by :meth:`Fleet.step`: its unsent assignments and results so far.

    ``known`` maps each worker to its membership generation when it joined the dispatcher
    (a changed generation is a restarted worker that lost its queue).
    """

    disp: Dispatcher
    pending: list = dataclasses.field(default_factory=list)
    got: list = dataclasses.field(default_factory=list)
    known: dict = dataclasses.field(default_factory=dict)
