"""``navrl sim-worker``: one resident scene, G rollouts in lockstep, one inference request a step.

The worker declares ``<ns>/alive/sim_worker/<id>`` and announces itself (signed, from a
background thread, :class:`~rl_service.net.membership.Announcer`), takes :class:`RolloutJob`
messages on its jobs key (sealed by the learner; anything that does not open under the fleet
key is dropped and counted on status), makes the job's scene resident (a scene switch is
counted), resets the G episodes of the seed, and steps them in lockstep: each step sends ONE
batched :class:`InferenceRequest` (the newest frame of every running episode; the
instruction only on step 0) to an announced, live inference server (a liveliness token alone
is not one) that serves the weights of the job's run and epoch, decodes the returned RVQ
codes to waypoints, executes them, and finally publishes one :class:`RolloutResult` per
episode. A job it cannot run is answered with a :class:`JobFailure` naming the cause and
whose fault it is (``cause``): ``seed`` for the simulator's errors on that seed (an unknown
scene, a failing reset or step), ``infra`` for inference (no announced server within
``inference.request_timeout_s``, a timeout, an error reply), ``worker`` for what this worker
cannot run (a codebook other than its tokenizer's, a group over ``fleet.max_group_size``);
then it takes the next job. Callbacks only check and enqueue; SIGINT / SIGTERM stop it
between jobs. ``sim.simulator`` picks the :class:`~rl_service.interfaces.SceneSimulator` it
drives (``mujoco``: the three tasks; ``probe``: the known-answer probe task of ``navrl bench
learn``).

Offers:
    main, WorkerArgs, run_job, simulator_factory, JobError.
"""

from __future__ import annotations

import queue
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rl_service.config import NavrlConfig
from rl_service.interfaces import SceneSimulator
from rl_service.net.envelope import FleetAuth
from rl_service.net.keys import ROLE_DISPATCHER, ROLE_INFER, ROLE_LEARNER, ROLE_SIM_WORKER, Keys
from rl_service.net.membership import Announcer, Membership
from rl_service.net.messages import (
    CAUSE_INFRA,
    CAUSE_SEED,
    CAUSE_WORKER,
    InferenceRequest,
    JobFailure,
    MessageError,
    RolloutJob,
    RolloutResult,
    StatusRecord,
    decode,
)
from rl_service.net.signing import learner_verifier, verify_job
from rl_service.net.transport import open_session, put_message, query_message, subscribe
from rl_service.policy.meta import check_codebook
from rl_service.runtime.startlog import log_start
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import Vocabulary
from sim_worker.episode_sim import MujocoEpisodeSim
from sim_worker.simulator import SceneCache

__all__ = ["JobError", "WorkerArgs", "main", "run_job", "simulator_factory"]


@dataclass(frozen=True)
class WorkerArgs:
    """Process arguments."""

    worker_id: str
    tokenizer: str
    connect: tuple[str, ...] = ()
    status_every_s: float = 2.0
    infer_timeout_s: float | None = None  # seconds; None: inference.request_timeout_s


@dataclass
class _Stats:
    # episodes the server still caches that ended after this worker's last request
    unreleased: list[str] = field(default_factory=list)
    released: set[str] = field(default_factory=set)  # of the running job, so far
    jobs: int = 0
    episodes: int = 0
    decisions: int = 0
    scene_switches: int = 0
    errors: int = 0
    busy_s: float = 0.0
    infer_s: float = 0.0
    last_error: str = ""
    scene: str = ""
    failures: dict = None  # cause -> jobs failed for it
    refused_jobs: int = 0  # opened, but not from a dispatcher, or not a job

    def __post_init__(self) -> None:
        self.failures = {CAUSE_SEED: 0, CAUSE_WORKER: 0, CAUSE_INFRA: 0}


class JobError(RuntimeError):
    """A job that could not run, and whose fault that is (a ``JobFailure.cause``)."""

    def __init__(self, cause: str, detail: str) -> None:
        super().__init__(detail)
        self.cause = cause


def _seed_call(fn, *args):
    """Call a simulator method; its errors are the seed's (an unknown scene, a bad reset)."""
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001 - whatever the simulator raises on this seed
        text = str(exc) if isinstance(exc, MessageError) else f"{type(exc).__name__}: {exc}"
        raise JobError(CAUSE_SEED, text) from exc


def simulator_factory(
    cfg: NavrlConfig, cache: SceneCache | None = None
) -> Callable[[], SceneSimulator]:
    """A maker of the simulators ``cfg.sim.simulator`` names, one per concurrent episode.

    MuJoCo simulators made by one factory share one :class:`SceneCache` (``cache``, or a
    new one), so the G members of a job build the scene's CPU-side assets once.
    """
    if cfg.sim.simulator == "probe":
        from sim_worker.probe_sim import ProbeSim

        return lambda: ProbeSim(cfg)
    shared = cache if cache is not None else SceneCache()
    return lambda: MujocoEpisodeSim(cfg, cache=shared)


def run_job(
    job: RolloutJob,
    sims: list[SceneSimulator],
    infer,
    tokenizer: RVQTokenizer,
    vocab: Vocabulary,
    worker_id: str,
    stats: _Stats | None = None,
    make_sim: Callable[[], SceneSimulator] | None = None,
    max_group: int = 16,
) -> list[RolloutResult]:
    """Run the job's group members in lockstep; ``infer(request) -> InferenceReply``.

    ``sims`` grows (by ``make_sim()``) to the job's group size; without ``make_sim`` the new
    ones are MuJoCo simulators sharing the scene cache of ``sims[0]``.

    Raises:
        JobError: The job cannot run, with its cause: ``worker`` for a group over
            ``max_group`` or another codebook, ``seed`` for the simulator's errors,
            ``infra`` for an inference that failed or an error reply.
    """
    stats = stats or _Stats()
    if job.group_size > max_group or len(job.group_indices) > max_group:
        raise JobError(
            CAUSE_WORKER,
            f"group_size: expected at most fleet.max_group_size = {max_group} rollouts per "
            f"job, got group_size {job.group_size} with {len(job.group_indices)} members",
        )
    try:
        check_codebook(job.codebook_hash, tokenizer, "the served policy")
    except Exception as exc:  # noqa: BLE001 - this worker's tokenizer, not the seed
        raise JobError(CAUSE_WORKER, f"{type(exc).__name__}: {exc}") from exc
    members = list(job.group_indices)
    if len(sims) < len(members) and make_sim is None:
        make_sim = simulator_factory(sims[0].cfg, sims[0].sim.cache)
    while len(sims) < len(members):
        sims.append(make_sim())
    if any([_seed_call(s.load_scene, job.scene_id) for s in sims[: len(members)]]):
        stats.scene_switches += 1  # (every simulator loads it)
        stats.scene = job.scene_id
    tag = uuid.uuid4().hex[:8]
    eps = []
    for sim, g in zip(sims, members, strict=False):
        frame, instruction = _seed_call(sim.reset, job.task, job.seed)
        eps.append(
            {
                "g": g,
                "sim": sim,
                "id": f"{worker_id}-{tag}-{g}",
                "frame": frame,
                "instruction": instruction,
                "step": 0,
                "done": False,
                "rec": [],
            }
        )
    stop_idx = vocab.reserved("stop")
    finished, stats.unreleased = stats.unreleased, []  # ended on an earlier job's last step
    try:
        _lockstep(eps, job, infer, tokenizer, vocab, worker_id, stats, finished, stop_idx)
    finally:  # the last step's (or a failed job's) episodes: released with the next request
        stats.unreleased += [e["id"] for e in eps if e["id"] not in stats.released]
        stats.released.clear()
    results = []
    for e in eps:
        obs, toks, lps, versions, events = zip(*e["rec"], strict=True)
        f = e["final"]
        results.append(
            RolloutResult(
                job_id=job.job_id,
                iteration=job.iteration,
                seed=job.seed,
                group_index=e["g"],
                worker_id=worker_id,
                task=job.task,
                scene_hash=e["sim"].scene_hash,
                instruction=e["instruction"],
                tokens=np.stack(toks).astype(np.int32),
                logprobs=np.stack(lps).astype(np.float32),
                policy_versions=np.asarray(versions, np.int64),
                events=np.asarray(events, np.uint8),
                frames=np.stack(obs),
                metrics={k: float(v) for k, v in f.metrics.items()},
                reward=float(f.reward),
                reward_terms={k: float(v) for k, v in f.reward_terms.items()},
                success=bool(f.metrics.get("success", 0.0)),
            )
        )
        stats.episodes += 1
    stats.jobs += 1
    return results


def _lockstep(eps, job, infer, tokenizer, vocab, worker_id, stats, finished, stop_idx) -> None:
    """Step the episodes in lockstep, one batched request a step, until all are done.

    ``finished`` starts with episodes to release on the server (ended before); each
    request carries those that ended since the previous one, recorded in
    ``stats.released`` once a reply came back.
    """
    while True:
        active = [e for e in eps if not e["done"]]
        if not active:
            break
        req = InferenceRequest(
            request_id=uuid.uuid4().hex,
            worker_id=worker_id,
            episode_ids=tuple(e["id"] for e in active),
            step_index=np.array([e["step"] for e in active], np.int32),
            frames=np.stack([e["frame"] for e in active]),
            instructions=tuple(e["instruction"] if e["step"] == 0 else "" for e in active),
            prefix_len=job.prefix_len,
            sample=job.sample,
            finished_episodes=tuple(finished),
        )
        finished = []
        t0 = time.perf_counter()
        try:
            reply = infer(req)
        except Exception as exc:  # noqa: BLE001 - no server, a timeout, a bad reply
            raise JobError(CAUSE_INFRA, f"inference failed: {type(exc).__name__}: {exc}") from exc
        finally:
            stats.infer_s += time.perf_counter() - t0
        if not reply.ok:
            raise JobError(CAUSE_INFRA, f"inference server refused the request: {reply.error}")
        stats.released.update(req.finished_episodes)
        n = 2 + job.prefix_len
        for e, tokens, lps in zip(active, reply.tokens, reply.logprobs, strict=True):
            decision = vocab.decode_decision(tokens[:n])
            stop = decision.apos == stop_idx or decision.opos == stop_idx
            wp = tokenizer.decode_waypoints(np.asarray([decision.codes]))[0]
            obs = e["frame"]
            out = _seed_call(e["sim"].execute, wp, stop)
            e["rec"].append((obs, tokens, lps, reply.policy_version, out.events))
            e["frame"], e["step"] = out.frame, e["step"] + 1
            stats.decisions += 1
            if out.done:
                e["done"], e["final"] = True, out
                finished.append(e["id"])


def main(cfg: NavrlConfig, args: WorkerArgs, stop: threading.Event | None = None) -> int:
    """Serve rollout jobs until SIGINT / SIGTERM (or ``stop``)."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    keys = Keys(cfg.transport.namespace)
    auth = FleetAuth.from_config(cfg.transport, f"{ROLE_SIM_WORKER}/{args.worker_id}")
    learner_key = learner_verifier(cfg.transport, "simulator worker")  # jobs: its signature
    vocab = Vocabulary.from_config(cfg.tokens)
    tokenizer = RVQTokenizer.load(args.tokenizer)
    make_sim = simulator_factory(cfg)
    sims = [make_sim()]
    jobs: queue.Queue = queue.Queue()  # opened envelopes only
    servers = Membership(
        keys,
        ROLE_INFER,
        cfg.transport.member_timeout_s,
        log=lambda line: print(f"navrl sim-worker {args.worker_id}: {line}", file=sys.stderr),
    )
    stats = _Stats()

    connect = args.connect or cfg.transport.connect
    with open_session(cfg.transport, mode="client", connect=connect, listen=[]) as session:
        subscribe(session, keys.jobs(args.worker_id), auth, jobs.put)
        servers.attach(session, auth)
        announcer = Announcer(
            session, keys, auth, ROLE_SIM_WORKER, args.worker_id, cfg.transport.announce_every_s
        )
        log_start(
            "sim-worker", args.worker_id, cfg, connect, tokenizer=args.tokenizer,
            codebook=tokenizer.codebook_hash[:12], simulator=type(sims[0]).__name__,
        )  # fmt: skip

        timeout_s = args.infer_timeout_s or cfg.inference.request_timeout_s
        want: list = [None]  # (run id, epoch) whose weights the running job needs, or None

        def serving() -> set[str]:
            """Announced servers serving the weights the running job needs."""
            live = servers.members()
            if want[0] is None:
                return live
            return {
                s
                for s in live
                if (a := servers.announcement(s)) is not None and (a.run_id, a.epoch) == want[0]
            }

        def infer_rv(req: InferenceRequest):
            deadline = time.monotonic() + timeout_s
            while not (live := serving()) and time.monotonic() < deadline:
                if stop.wait(0.05):
                    break
            if not live:
                what = f" serving run {want[0][0]} epoch {want[0][1]}" if want[0] else ""
                raise TimeoutError(f"no announced inference server{what} within {timeout_s:g} s")
            server = _pick(args.worker_id, live)
            reply = query_message(session, keys.infer(server), req, auth, timeout_s)
            if reply.ok and want[0] is not None and (reply.run_id, reply.epoch) != want[0]:
                raise MessageError(
                    "epoch",
                    f"expected weights of run {want[0][0]} epoch {want[0][1]}, got run "
                    f"{reply.run_id!r} epoch {reply.epoch} from {server}",
                )
            return reply

        def run(job: RolloutJob) -> list[RolloutResult]:
            want[0] = (job.run_id, job.epoch) if job.run_id else None
            return run_job(
                job, sims, infer_rv, tokenizer, vocab, args.worker_id, stats, make_sim,
                cfg.fleet.max_group_size,
            )  # fmt: skip

        def status(seq: int) -> StatusRecord:
            metrics = {
                "jobs": stats.jobs,
                "episodes": stats.episodes,
                "decisions": stats.decisions,
                "scene_switches": stats.scene_switches,
                "resident_scene": stats.scene,
                "errors": stats.errors,
                **{f"failed_{cause}": n for cause, n in stats.failures.items()},
                "refused_jobs": stats.refused_jobs,
                "busy_s": stats.busy_s,
                "infer_wait_s": stats.infer_s,
                "queue_depth": jobs.qsize(),
                "infer_servers": len(servers.members()),
                "unannounced_servers": servers.unannounced,
                "last_error": stats.last_error,
            }
            if auth is not None:
                metrics.update(auth.stats.metrics())
            return StatusRecord(ROLE_SIM_WORKER, args.worker_id, seq, time.time(), metrics)

        seq, last = 0, 0.0
        with announcer:
            while not stop.is_set():
                try:
                    opened = jobs.get(timeout=0.2)
                except queue.Empty:
                    opened = None
                if opened is not None:
                    t0 = time.perf_counter()
                    _serve_job(opened, session, keys, auth, args, stats, run, learner_key)
                    stats.busy_s += time.perf_counter() - t0
                now = time.monotonic()
                if now - last >= args.status_every_s:
                    seq, last = seq + 1, now
                    put_message(
                        session, keys.status(ROLE_SIM_WORKER, args.worker_id), status(seq), auth
                    )
    return 0


def _serve_job(
    opened, session, keys: Keys, auth, args: WorkerArgs, stats: _Stats, run, learner_key=None
) -> None:
    """Decode one opened job, run it, publish its results or its failure (with its cause).

    A job sealed by another role, or (with ``learner_key``) not signed by the learner, is
    refused with a log line and no failure report: a forger holding the fleet key must not
    be able to fail a real job's id either.
    """
    if opened.sender and opened.role not in (ROLE_LEARNER, ROLE_DISPATCHER):
        stats.refused_jobs += 1
        stats.last_error = f"a job sealed by {opened.sender}, not a dispatcher: ignored"
        return
    job = None
    try:
        job = decode(opened.body, RolloutJob)
        if learner_key is not None:
            verify_job(job, learner_key)
    except MessageError as exc:
        stats.errors, stats.refused_jobs = stats.errors + 1, stats.refused_jobs + 1
        what = f"job {job.job_id}" if job is not None else "a malformed job"
        stats.last_error = f"refused {what} from {opened.sender}: {exc}"[:300]
        print(f"navrl sim-worker {args.worker_id}: {stats.last_error}", file=sys.stderr, flush=True)
        return
    try:
        for result in run(job):
            put_message(session, keys.results(), result, auth)
    except Exception as exc:  # noqa: BLE001 - report the job, keep serving
        cause = exc.cause if isinstance(exc, JobError) else CAUSE_WORKER
        why = (
            str(exc)
            if isinstance(exc, (MessageError, JobError))
            else f"{type(exc).__name__}: {exc}"
        )
        stats.errors, stats.last_error = stats.errors + 1, why[:300]
        stats.failures[cause] += 1
        print(
            f"navrl sim-worker {args.worker_id}: job {job.job_id} failed ({cause}): {why}",
            file=sys.stderr,
            flush=True,
        )
        failure = JobFailure(job.job_id, job.iteration, job.seed, args.worker_id, why[:2000], cause)
        put_message(session, keys.failures(), failure, auth)


def _pick(worker_id: str, servers: set[str]) -> str:
    """Rendezvous choice of inference server, so an episode's requests go to one server."""
    import hashlib

    return max(sorted(servers), key=lambda s: hashlib.sha256(f"{s}|{worker_id}".encode()).digest())
