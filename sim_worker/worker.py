"""``navrl sim-worker``: one resident scene, G rollouts in lockstep, one inference request a step.

The worker declares ``<ns>/alive/sim_worker/<id>``, takes :class:`RolloutJob` messages on
its jobs key, makes the job's scene resident (a scene switch is counted), resets the G
episodes of the seed, and steps them in lockstep: each step sends ONE batched
:class:`InferenceRequest` (the newest frame of every running episode; the instruction only
on step 0) to an inference server, decodes the returned RVQ codes to waypoints, executes
them, and finally publishes one :class:`RolloutResult` per episode. A job it cannot run (an
unknown scene, a codebook other than its tokenizer's, a simulator or inference error) is
answered with a :class:`JobFailure` naming the cause, and the worker takes the next job.
Callbacks only enqueue; SIGINT / SIGTERM stop it between jobs. ``sim.simulator`` picks the
:class:`~rl_service.interfaces.SceneSimulator` it drives (``mujoco``: the three tasks;
``probe``: the known-answer probe task of ``navrl bench learn``).

Offers:
    main, WorkerArgs, run_job, simulator_factory.
"""

from __future__ import annotations

import queue
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from rl_service.config import NavrlConfig
from rl_service.interfaces import SceneSimulator
from rl_service.keys import ROLE_INFER, ROLE_SIM_WORKER, Keys
from rl_service.messages import (
    InferenceRequest,
    JobFailure,
    MessageError,
    RolloutJob,
    RolloutResult,
    StatusRecord,
    decode,
)
from rl_service.policy import check_codebook
from rl_service.rvq import RVQTokenizer
from rl_service.tokens import Vocabulary
from rl_service.transport import open_session, put_message, query_message
from sim_worker.episode_sim import MujocoEpisodeSim
from sim_worker.simulator import SceneCache

__all__ = ["WorkerArgs", "main", "run_job", "simulator_factory"]


@dataclass(frozen=True)
class WorkerArgs:
    """Process arguments."""

    worker_id: str
    tokenizer: str
    connect: tuple[str, ...] = ()
    status_every_s: float = 2.0
    infer_timeout_s: float = 60.0


@dataclass
class _Stats:
    jobs: int = 0
    episodes: int = 0
    decisions: int = 0
    scene_switches: int = 0
    errors: int = 0
    busy_s: float = 0.0
    infer_s: float = 0.0
    last_error: str = ""
    scene: str = ""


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
) -> list[RolloutResult]:
    """Run the job's group members in lockstep; ``infer(request) -> InferenceReply``.

    ``sims`` grows (by ``make_sim()``) to the job's group size; without ``make_sim`` the new
    ones are MuJoCo simulators sharing the scene cache of ``sims[0]``.
    """
    stats = stats or _Stats()
    check_codebook(job.codebook_hash, tokenizer, "the served policy")
    members = list(job.group_indices)
    if len(sims) < len(members) and make_sim is None:
        make_sim = simulator_factory(sims[0].cfg, sims[0].sim.cache)
    while len(sims) < len(members):
        sims.append(make_sim())
    if any([s.load_scene(job.scene_id) for s in sims[: len(members)]]):  # load every one
        stats.scene_switches += 1
        stats.scene = job.scene_id
    tag = uuid.uuid4().hex[:8]
    eps = []
    for sim, g in zip(sims, members, strict=False):
        frame, instruction = sim.reset(job.task, job.seed)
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
    finished: list[str] = []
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
        reply = infer(req)
        stats.infer_s += time.perf_counter() - t0
        if not reply.ok:
            raise RuntimeError(f"inference server refused the request: {reply.error}")
        n = 2 + job.prefix_len
        for e, tokens, lps in zip(active, reply.tokens, reply.logprobs, strict=True):
            decision = vocab.decode_decision(tokens[:n])
            stop = decision.apos == stop_idx or decision.opos == stop_idx
            wp = tokenizer.decode_waypoints(np.asarray([decision.codes]))[0]
            obs = e["frame"]
            out = e["sim"].execute(wp, stop)
            e["rec"].append((obs, tokens, lps, reply.policy_version, out.events))
            e["frame"], e["step"] = out.frame, e["step"] + 1
            stats.decisions += 1
            if out.done:
                e["done"], e["final"] = True, out
                finished.append(e["id"])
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


def main(cfg: NavrlConfig, args: WorkerArgs, stop: threading.Event | None = None) -> int:
    """Serve rollout jobs until SIGINT / SIGTERM (or ``stop``)."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    keys = Keys(cfg.transport.namespace)
    vocab = Vocabulary.from_config(cfg.tokens)
    tokenizer = RVQTokenizer.load(args.tokenizer)
    make_sim = simulator_factory(cfg)
    sims = [make_sim()]
    jobs: queue.Queue = queue.Queue()
    servers: set[str] = set()
    stats = _Stats()

    def on_server(sample) -> None:
        _, sid = keys.parse_alive(str(sample.key_expr))
        if sample.kind == zenoh.SampleKind.PUT:
            servers.add(sid)
        else:
            servers.discard(sid)

    connect = args.connect or cfg.transport.connect
    with open_session(cfg.transport, mode="client", connect=connect, listen=[]) as session:
        session.declare_subscriber(
            keys.jobs(args.worker_id), lambda s: jobs.put(bytes(s.payload.to_bytes()))
        )
        session.liveliness().declare_subscriber(keys.alive_all(ROLE_INFER), on_server, history=True)
        token = session.liveliness().declare_token(keys.alive(ROLE_SIM_WORKER, args.worker_id))

        def infer_rv(req: InferenceRequest):
            deadline = time.monotonic() + args.infer_timeout_s
            while not servers and time.monotonic() < deadline and not stop.is_set():
                time.sleep(0.05)
            if not servers:
                raise TimeoutError("no inference server alive")
            server = _pick(args.worker_id, servers)
            return query_message(session, keys.infer(server), req, args.infer_timeout_s)

        seq, last = 0, 0.0
        while not stop.is_set():
            try:
                data = jobs.get(timeout=0.2)
            except queue.Empty:
                data = None
            if data is not None:
                t0 = time.perf_counter()
                job = None
                try:
                    job = decode(data, RolloutJob)
                    for result in run_job(
                        job, sims, infer_rv, tokenizer, vocab, args.worker_id, stats, make_sim
                    ):
                        put_message(session, keys.results(), result)
                except Exception as exc:  # noqa: BLE001 - report the job, keep serving
                    why = (
                        str(exc)
                        if isinstance(exc, MessageError)
                        else f"{type(exc).__name__}: {exc}"
                    )
                    stats.errors, stats.last_error = stats.errors + 1, why[:300]
                    what = f"job {job.job_id}" if job is not None else "a malformed job"
                    print(
                        f"navrl sim-worker {args.worker_id}: {what} failed: {why}",
                        file=sys.stderr,
                        flush=True,
                    )
                    if job is not None:
                        failure = JobFailure(
                            job.job_id, job.iteration, job.seed, args.worker_id, why[:2000]
                        )
                        put_message(session, keys.failures(), failure)
                stats.busy_s += time.perf_counter() - t0
            now = time.monotonic()
            if now - last >= args.status_every_s:
                seq, last = seq + 1, now
                put_message(
                    session,
                    keys.status(ROLE_SIM_WORKER, args.worker_id),
                    StatusRecord(
                        role=ROLE_SIM_WORKER,
                        process_id=args.worker_id,
                        seq=seq,
                        time=time.time(),
                        metrics={
                            "jobs": stats.jobs,
                            "episodes": stats.episodes,
                            "decisions": stats.decisions,
                            "scene_switches": stats.scene_switches,
                            "resident_scene": stats.scene,
                            "errors": stats.errors,
                            "busy_s": stats.busy_s,
                            "infer_wait_s": stats.infer_s,
                            "queue_depth": jobs.qsize(),
                            "last_error": stats.last_error,
                        },
                    ),
                )
        token.undeclare()
    return 0


def _pick(worker_id: str, servers: set[str]) -> str:
    """Rendezvous choice of inference server, so an episode's requests go to one server."""
    import hashlib

    return max(sorted(servers), key=lambda s: hashlib.sha256(f"{s}|{worker_id}".encode()).digest())
