"""``navrl bench load``: many synthetic workers against one inference server, through a router.

A real ``navrl router`` and a real ``navrl infer-server`` (the tiny preset, a randomly
initialised policy) run as their own processes on a free loopback port. N synthetic
simulator workers (``--workers 64,256``: one run each) are threads in a few generator
processes (:data:`GENERATORS`), each thread with its own sealed identity
(``sim_worker/load<i>``: its own envelope sender, boot and sequence numbers, as a real
worker's) and, like a real worker, one request in flight: episodes of
:data:`EPISODE_STEPS` decisions, :data:`GROUP` episodes per request in lockstep, started at
step 0 with an instruction, stepped one frame at a time and released with
``finished_episodes``, then the next episode. Each run lasts ``--duration`` seconds.

Reported per N: throughput (decisions served per second), the p50 / p99 / max request
latency per worker (and their spread over the workers), fairness of the server's service
(decisions per worker: min / max share against the even share, Jain's index
``(sum x)^2 / (n sum x^2)``, 1 when even; the longest a request of one worker waited while
other workers' requests were served, and how many were served meanwhile), the RSS of the
server and the router (peak and at the end), and the server's own counters.

Past capacity: the same N workers again for a short phase (:data:`OVERLOAD_S`) against a
server whose waiting room is smaller than N (``inference.max_queued_requests`` = N /
:data:`OVERLOAD_QUEUE_PER`, at least 2) and no think time: requests past the bound get an immediate
"server busy" error reply (the worker backs off and retries the same step); the report
counts them, checks every request got a reply (served or refused) before its timeout, and
gives the longest wait, so the bound is a clear refusal and never an unbounded wait.

Offers:
    run, generate (a generator process's function), fairness.
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import threading
import time
import uuid
from bisect import bisect_left, bisect_right
from pathlib import Path
from typing import Any

import numpy as np

from rl_service.app.bench.procstat import proc_sample

__all__ = ["fairness", "generate", "run"]

GENERATORS = 2  # generator processes (the workers' threads are split over them)
GROUP = 2  # episodes per request (a job's G rollouts in lockstep)
EPISODE_STEPS = 8  # decisions per episode
REQUEST_TIMEOUT_S = 20.0  # a synthetic worker's reply timeout
OVERLOAD_S = 10.0  # seconds of the past-capacity phase
OVERLOAD_QUEUE_PER = 8  # workers per waiting-room place in the past-capacity phase
BUSY_BACKOFF_S = 0.05  # a refused worker's wait before it retries the same step
SETTINGS = (
    "policy.preset=tiny",
    "rvq.codebook_size=16",
    "tokens.codebook_size=16",
)


def _worker(session, auth, keys, wid: str, frames, stop_at: float, think_s: float, out: list):
    """One synthetic worker: episodes of GROUP x EPISODE_STEPS decisions until ``stop_at``.

    Appends ``(t_sent, t_replied, decisions, status)`` per request (status ``ok``, ``busy``,
    ``error`` or ``timeout``) to ``out``.
    """
    from rl_service.net.messages import InferenceRequest
    from rl_service.net.transport import query_message

    finished: tuple[str, ...] = ()
    k = 0
    while time.time() < stop_at:
        ids = tuple(f"{wid}-{uuid.uuid4().hex[:8]}-{g}" for g in range(GROUP))
        step = 0
        while step < EPISODE_STEPS and time.time() < stop_at:
            k += 1
            req = InferenceRequest(
                request_id=uuid.uuid4().hex,
                worker_id=wid,
                episode_ids=ids,
                step_index=np.full(GROUP, step, np.int32),
                frames=frames[k % len(frames)],
                instructions=tuple("go to the sofa" if step == 0 else "" for _ in ids),
                prefix_len=3,
                sample=True,
                finished_episodes=finished,
            )
            t0 = time.time()
            try:
                reply = query_message(session, keys.infer("s0"), req, auth, REQUEST_TIMEOUT_S)
                status = "ok" if reply.ok else ("busy" if "server busy" in reply.error else "error")
            except TimeoutError:
                status = "timeout"
            except Exception:  # noqa: BLE001 - counted; the worker goes on
                status = "error"
            t1 = time.time()
            out.append((t0, t1, GROUP if status == "ok" else 0, status))
            if status == "ok":
                finished = ()
                step += 1
                if think_s:
                    time.sleep(think_s)
            elif status == "busy":
                time.sleep(BUSY_BACKOFF_S)  # then the same step again (nothing was cached)
            else:
                break  # a failed episode: start another (as a worker's failed job)
        finished = ids


def generate(
    endpoint: str, settings: list[str], worker_ids: list[str], start_at: float,
    duration_s: float, think_s: float, out: str,
) -> int:  # fmt: skip
    """A generator process: ``worker_ids`` as threads over one client session; records to ``out``.

    Every worker has its own :class:`~rl_service.net.envelope.FleetAuth` (sender
    ``sim_worker/<id>``), so the server sees and checks each as a separate process would be.
    """
    from rl_service.config import load_config
    from rl_service.net.envelope import FleetAuth
    from rl_service.net.keys import ROLE_SIM_WORKER, Keys
    from rl_service.net.transport import open_session

    cfg = load_config(None, settings)
    keys = Keys(cfg.transport.namespace)
    key = os.environ[cfg.transport.shared_key_env].encode()
    run_id = cfg.transport.run_id or cfg.transport.namespace
    h, w = cfg.sim.image_height, cfg.sim.image_width
    rng = np.random.default_rng(len(worker_ids))
    frames = [rng.integers(0, 256, (GROUP, h, w, 3), dtype=np.uint8) for _ in range(4)]
    records: dict[str, list] = {wid: [] for wid in worker_ids}
    with open_session(cfg.transport, mode="client", connect=[endpoint], listen=[]) as session:
        threads = []
        for wid in worker_ids:
            auth = FleetAuth(key, run_id, f"{ROLE_SIM_WORKER}/{wid}", cfg.transport.replay_window_s)
            t = threading.Thread(
                target=_worker,
                args=(session, auth, keys, wid, frames, start_at + duration_s, think_s,
                      records[wid]),
                daemon=True,
            )  # fmt: skip
            threads.append(t)
        time.sleep(max(0.0, start_at - time.time()))
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=duration_s + REQUEST_TIMEOUT_S + 30)
    Path(out).write_text(json.dumps(records))
    return 0


def fairness(records: dict[str, list]) -> dict[str, Any]:
    """How evenly the server served the workers, from their request records.

    Args:
        records: ``worker -> [(t_sent, t_replied, decisions, status), ...]``.

    Returns:
        ``jain_index`` of decisions per worker, ``min_share`` / ``max_share`` (a worker's
        decisions over the even share; 1 each when even), and the longest a request waited
        while other workers' requests were served (``max_wait_while_others_served_s``) with
        the number served meanwhile (``max_others_served_during_one_wait``).
    """
    per = np.array([sum(r[2] for r in recs) for recs in records.values()], float)
    n, total = len(per), float(per.sum())
    jain = total**2 / (n * float((per**2).sum())) if total > 0 else None
    done = sorted((r[1], w) for w, recs in records.items() for r in recs if r[3] == "ok")
    ends = [t for t, _ in done]
    worst_wait, worst_others = 0.0, 0
    for w, recs in records.items():
        for t0, t1, _, _ in recs:
            lo, hi = bisect_right(ends, t0), bisect_left(ends, t1)
            others = sum(1 for _, w2 in done[lo:hi] if w2 != w)
            if others and t1 - t0 > worst_wait:
                worst_wait = t1 - t0
            worst_others = max(worst_others, others)
    even = total / n if n else 0.0
    return {
        "jain_index": jain,
        "min_share": float(per.min() / even) if even else None,
        "max_share": float(per.max() / even) if even else None,
        "decisions_min_worker": int(per.min()) if n else 0,
        "decisions_max_worker": int(per.max()) if n else 0,
        "max_wait_while_others_served_s": worst_wait,
        "max_others_served_during_one_wait": worst_others,
    }


def _latency(records: dict[str, list]) -> dict[str, Any]:
    """p50 / p99 / max request latency per worker (served requests), summarised over workers."""
    per = {}
    for w, recs in records.items():
        lat = np.array([r[1] - r[0] for r in recs if r[3] == "ok"])
        if lat.size:
            per[w] = (np.percentile(lat, 50), np.percentile(lat, 99), lat.max())
    if not per:
        return {}
    p50, p99, mx = (np.array([v[i] for v in per.values()]) for i in range(3))
    every = np.array([r[1] - r[0] for recs in records.values() for r in recs if r[3] == "ok"])
    return {
        "all_requests_ms": {
            "p50": float(np.percentile(every, 50) * 1e3),
            "p99": float(np.percentile(every, 99) * 1e3),
            "max": float(every.max() * 1e3),
        },
        "per_worker_p50_ms": {"min": float(p50.min() * 1e3), "median": float(np.median(p50) * 1e3),
                              "max": float(p50.max() * 1e3)},
        "per_worker_p99_ms": {"min": float(p99.min() * 1e3), "median": float(np.median(p99) * 1e3),
                              "max": float(p99.max() * 1e3)},
        "per_worker_max_ms": {"min": float(mx.min() * 1e3), "median": float(np.median(mx) * 1e3),
                              "max": float(mx.max() * 1e3)},
    }  # fmt: skip


def _status_reader(cfg, endpoint: str, auth, latest: dict) -> tuple:
    """A client session keeping the server's latest status metrics in ``latest``."""
    from rl_service.net.keys import Keys
    from rl_service.net.messages import StatusRecord, decode
    from rl_service.net.transport import open_session, subscribe

    keys = Keys(cfg.transport.namespace)
    session = open_session(cfg.transport, mode="client", connect=[endpoint], listen=[])
    sess = session.__enter__()

    def on(opened) -> None:
        rec = decode(opened.body, StatusRecord)
        latest[rec.process_id] = dict(rec.metrics)

    subscribe(sess, keys.status_all(), auth, on)
    return session


def _phase(
    cfg, sets, ep, env, d: Path, n: int, duration_s: float, think_s: float, pids, tag: str
) -> dict[str, Any]:
    """One phase: N workers over :data:`GENERATORS` processes; records, RSS peaks, wall time."""
    from rl_service.runtime.child import FunctionSpec, child_argv, spec_stdin

    ids = [f"load{i:04d}" for i in range(n)]
    parts = [ids[k::GENERATORS] for k in range(GENERATORS)]
    start_at = time.time() + 3.0  # every generator's session is open by then
    procs = []
    for k, part in enumerate(parts):
        out = d / f"{tag}-gen{k}.json"
        spec = FunctionSpec(
            "rl_service.app.bench.load.generate",
            {"endpoint": ep, "settings": list(sets), "worker_ids": part, "start_at": start_at,
             "duration_s": duration_s, "think_s": think_s, "out": str(out)},
        )  # fmt: skip
        with spec_stdin(spec) as stdin:
            log = open(d / f"{tag}-gen{k}.log", "w")  # noqa: SIM115
            procs.append((subprocess.Popen(child_argv(), stdin=stdin, env=env, stdout=log,
                                           stderr=subprocess.STDOUT), out, log))  # fmt: skip
    peaks: dict[str, float] = {}
    while any(p.poll() is None for p, _, _ in procs):
        for name, pid in pids.items():
            s = proc_sample(pid)
            if s is not None:
                peaks[name] = max(peaks.get(name, 0.0), s["rss_mb"])
        time.sleep(0.5)
    records: dict[str, list] = {}
    for p, out, log in procs:
        log.close()
        if p.returncode != 0 or not out.is_file():
            raise RuntimeError(f"a load generator exited with {p.returncode}: see {log.name}")
        records.update(json.loads(out.read_text()))
    return {"records": records, "rss_peak_mb": peaks, "start_at": start_at}


def _summary(records: dict[str, list], duration_s: float) -> dict[str, Any]:
    flat = [r for recs in records.values() for r in recs]
    by = {s: sum(1 for r in flat if r[3] == s) for s in ("ok", "busy", "error", "timeout")}
    decisions = sum(r[2] for r in flat)
    return {
        "requests": len(flat),
        "requests_by_status": by,
        "decisions": decisions,
        "decisions_per_s": decisions / duration_s,
        "latency": _latency(records),
        "fairness": fairness(records),
        "longest_reply_s": max((r[1] - r[0] for r in flat), default=0.0),
    }


def _server(fleet, cfg_sets, ckpt, ep, name: str):
    from rl_service.app.fleet.programs import infer_server_argv

    return fleet.spawn(name, infer_server_argv("s0", ckpt, ep, sets=cfg_sets))


def _wait_serving(latest: dict, timeout_s: float = 120.0) -> None:
    deadline = time.time() + timeout_s
    while "s0" not in latest:
        if time.time() > deadline:
            raise RuntimeError("the inference server sent no status within 120 s")
        time.sleep(0.2)


def run(
    workers: tuple[int, ...] = (64, 256),
    duration_s: float = 30.0,
    think_ms: float = 0.0,
    root: str | Path | None = None,
    overload: bool = True,
    overrides: tuple[str, ...] = (),
) -> dict[str, Any]:
    """Run the load bench for each N of ``workers``; returns the report.

    Args:
        workers: Synthetic worker counts, one run each.
        duration_s: Seconds of each run's measured phase.
        think_ms: A worker's pause after each served decision (its simulator's time), ms.
        root: Folder of the assets and logs (default ``runs/bench/load-<stamp>``).
        overload: Also run the past-capacity phase for each N.
        overrides: ``KEY=VALUE`` settings over the bench's.
    """
    import torch

    from rl_service.app.fleet.local import LocalFleet
    from rl_service.app.fleet.programs import router_argv
    from rl_service.config import load_config
    from rl_service.net.envelope import FleetAuth
    from rl_service.net.signing import LearnerSigner
    from rl_service.net.transport import free_port
    from rl_service.policy import NavVLM, TorchPolicy, save_policy
    from rl_service.tokens.vocab import Vocabulary

    stamp = time.strftime("%Y%m%d-%H%M%S")
    root = Path(root) if root is not None else Path("runs") / "bench" / f"load-{stamp}"
    root.mkdir(parents=True, exist_ok=True)
    signer = LearnerSigner.generate()  # the servers need a learner key; none publishes here
    namespace = f"benchload{os.getpid()}{secrets.token_hex(3)}"
    sets = [*SETTINGS, f"transport.namespace={namespace}",
            f"transport.learner_public_key={signer.public_hex}",
            f"inference.request_timeout_s={REQUEST_TIMEOUT_S}", *overrides]  # fmt: skip
    cfg = load_config(None, sets)
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(0)
    policy = TorchPolicy(NavVLM.from_preset("tiny", vocab.size), vocab, cfg.history)
    ckpt = root / "policy.safetensors"
    save_policy(policy, ckpt, "0" * 64)  # no tokenizer: the synthetic workers decode nothing
    key = secrets.token_hex(32)
    threads = os.environ.get("OMP_NUM_THREADS", "1")
    env = {**os.environ, cfg.transport.shared_key_env: key, "PYTHONUNBUFFERED": "1",
           "OMP_NUM_THREADS": threads}  # fmt: skip
    run_id = cfg.transport.run_id or cfg.transport.namespace
    auth = FleetAuth(key.encode(), run_id, "dispatcher/loadbench", cfg.transport.replay_window_s)
    report: dict[str, Any] = {"bench": "load", "runs": {}}
    for n in workers:
        ep = f"tcp/127.0.0.1:{free_port()}"
        d = root / f"n{n}"
        fleet = LocalFleet(d, env)
        latest: dict[str, dict] = {}
        status = None
        try:
            fleet.spawn_router(router_argv(ep, sets=sets))
            _server(fleet, sets, ckpt, ep, "infer-s0")
            status = _status_reader(cfg, ep, auth, latest)
            _wait_serving(latest)
            pids = {"server": fleet.procs["infer-s0"].pid, "router": fleet.procs["router"].pid}
            rss0 = {k: (proc_sample(p) or {}).get("rss_mb") for k, p in pids.items()}
            ph = _phase(cfg, sets, ep, env, d, n, duration_s, think_ms / 1e3, pids, "load")
            rss1 = {k: (proc_sample(p) or {}).get("rss_mb") for k, p in pids.items()}
            time.sleep(2.5)  # the server's next status after the phase
            out = {
                "workers": n,
                "duration_s": duration_s,
                **_summary(ph["records"], duration_s),
                "rss_mb": {
                    k: {"before": rss0[k], "peak": ph["rss_peak_mb"].get(k), "end": rss1[k]}
                    for k in pids
                },  # fmt: skip
                "server_status": {
                    k: latest.get("s0", {}).get(k)
                    for k in (
                        "requests",
                        "decisions",
                        "batches",
                        "mean_batch",
                        "p50_batch",
                        "max_batch",
                        "refused",
                        "errors",
                        "busy_refusals",
                        "cached_episodes",
                        "auth_refused",
                        "replay_guard_entries",
                    )
                },  # fmt: skip
            }
            fleet.procs["infer-s0"].send_signal(2)
            fleet.procs["infer-s0"].wait(timeout=30)
            if overload:
                latest.clear()
                room = max(2, n // OVERLOAD_QUEUE_PER)
                over = [*sets, f"inference.max_queued_requests={room}"]
                _server(fleet, over, ckpt, ep, "infer-s0-overload")
                _wait_serving(latest)
                pids = {"server": fleet.procs["infer-s0-overload"].pid, "router": pids["router"]}
                ph = _phase(cfg, over, ep, env, d, n, OVERLOAD_S, 0.0, pids, "overload")
                s = _summary(ph["records"], OVERLOAD_S)
                out["past_capacity"] = {
                    "max_queued_requests": room,
                    "duration_s": OVERLOAD_S,
                    "requests_by_status": s["requests_by_status"],
                    "decisions_per_s": s["decisions_per_s"],
                    "longest_reply_s": s["longest_reply_s"],
                    "request_timeout_s": REQUEST_TIMEOUT_S,
                    "every_request_answered": s["requests_by_status"]["timeout"] == 0,
                    "refusal_message": _busy_text(d),
                }
            report["runs"][str(n)] = out
        finally:
            if status is not None:
                status.__exit__(None, None, None)
            fleet.stop()
        report["runs"][str(n)]["exit_codes"] = fleet.exit_codes
    report["config"] = {
        "generators": GENERATORS, "episodes_per_request": GROUP, "episode_steps": EPISODE_STEPS,
        "think_ms": think_ms, "max_batch": cfg.inference.max_batch,
        "max_wait_ms": cfg.inference.max_wait_ms, "policy_preset": "tiny",
        "frame": [cfg.sim.image_height, cfg.sim.image_width, 3], "settings": sets,
    }  # fmt: skip
    report["root"] = str(root)
    report["machine"] = {"cpus": os.cpu_count(), "load_avg_1m_at_end": os.getloadavg()[0]}
    return report


def _busy_text(d: Path) -> str:
    """The server's 'server busy' log line of the past-capacity phase (as a user sees it)."""
    path = d / "logs" / "infer-s0-overload.log"
    for line in path.read_text(errors="replace").splitlines() if path.is_file() else []:
        if "server busy" in line:
            return line[:300]
    return ""
