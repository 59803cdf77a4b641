"""``navrl bench e2e``: the fleet over zenoh against a single-process vector-env baseline.

Fleet: a router, 2 simulator workers and 1 inference server as separate processes; the bench
acts as the learner's dispatcher and sends rollout jobs (G rollouts each) and counts
decisions per second until every result is back. The fleet runs four times in the same run,
with every message sealed in the authenticated envelope (``transport.authenticate``, the
default) and without, side by side in the order on, off, off, on (throughput and the fleet's
CPU seconds per decision, the better of two each: other load on the machine only slows a
run); and the envelope's own cost is measured alone: seal and open of each message kind at
the bench's sizes, per message and per decision, as a share of the per-decision time.
Baseline, in the same run: the same simulators in ``gymnasium.vector.AsyncVectorEnv`` (2 G
envs, one subprocess each) with the same policy called once per step on the whole batch.
Also measured alone, in the same run: the per-decision CPU cost of the simulator, of
inference at the fleet's batch size, and of the zenoh round trip, giving the bound ``cores /
(sim + infer + transport)``. The report names the bottleneck and the inference batch-size
distribution.
"""

from __future__ import annotations

import json
import os
import queue
import secrets
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rl_service.app.fleet.programs import infer_server_argv, router_argv, sim_worker_argv
from rl_service.config import NavrlConfig
from rl_service.net.envelope import FleetAuth
from rl_service.net.keys import ROLE_DISPATCHER, ROLE_INFER, ROLE_SIM_WORKER, Keys
from rl_service.net.membership import Membership
from rl_service.net.messages import (
    InferenceReply,
    InferenceRequest,
    RolloutJob,
    RolloutResult,
    StatusRecord,
    decode,
    encode,
)
from rl_service.net.signing import LearnerSigner, sign_job
from rl_service.net.transport import free_port, open_session, put_message, subscribe
from rl_service.policy import EpisodeInput, NavVLM, TorchPolicy, save_policy
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import Vocabulary

SCENES = (
    "apartment-train-0000",
    "house-train-0000",
    "commercial-train-0000",
    "institution-train-0000",
    "outdoor-train-0000",
    "apartment-train-0001",
)


def _assets(cfg: NavrlConfig, d: Path) -> tuple[Path, Path]:
    from rl_service.tokens.motion import synthetic_chunks

    tok = RVQTokenizer.fit(
        synthetic_chunks(3000), codebook_size=cfg.rvq.codebook_size, iters=3, refine_rounds=0
    )
    tok.save(d / "rvq.safetensors")
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(0)
    policy = TorchPolicy(NavVLM.from_preset(cfg.policy.preset, vocab.size), vocab, cfg.history)
    save_policy(policy, d / "policy.safetensors", tok.codebook_hash)
    return d / "policy.safetensors", d / "rvq.safetensors"


def _fleet(
    cfg, sets, ckpt, tok, jobs_n: int, group: int, task: str, d: Path, authenticate: bool = True
) -> dict[str, Any]:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    key = secrets.token_hex(32)
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    env[cfg.transport.shared_key_env] = key
    signer = LearnerSigner.generate()  # the bench stands in for the learner: it signs jobs
    sets = [
        *sets,
        f"transport.authenticate={str(authenticate).lower()}",
        f"transport.learner_public_key={signer.public_hex}",
    ]
    auth = (
        FleetAuth(key.encode(), cfg.transport.run_id or cfg.transport.namespace,
                  f"{ROLE_DISPATCHER}/bench", cfg.transport.replay_window_s)
        if authenticate
        else None
    )  # fmt: skip
    procs = [
        subprocess.Popen(
            router_argv(ep, sets=sets),
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
    ]
    procs[0].stdout.readline()  # "listening"
    logs = open(d / f"fleet-{'auth' if authenticate else 'plain'}.log", "w")
    out = {"env": env, "stdout": logs, "stderr": subprocess.STDOUT}
    procs.append(subprocess.Popen(infer_server_argv("s0", ckpt, ep, sets=sets), **out))
    for w in ("w0", "w1"):
        procs.append(subprocess.Popen(sim_worker_argv(w, tok, ep, sets=sets), **out))
    keys = Keys(cfg.transport.namespace)
    results: queue.Queue = queue.Queue()
    statuses: dict[str, StatusRecord] = {}
    workers_m = Membership(keys, ROLE_SIM_WORKER, cfg.transport.member_timeout_s)
    servers_m = Membership(keys, ROLE_INFER, cfg.transport.member_timeout_s)
    try:
        with open_session(cfg.transport, mode="client", connect=[ep], listen=[]) as s:
            subscribe(s, keys.results(), auth, lambda o: results.put(o.body))
            subscribe(s, keys.status_all(), auth, lambda o: _keep_status(statuses, o.body))
            workers_m.attach(s, auth)
            servers_m.attach(s, auth)
            deadline = time.monotonic() + 120
            while len(workers_m.members()) < 2 or not servers_m.members():  # all announced
                if time.monotonic() > deadline:
                    raise TimeoutError("the fleet did not announce itself within 120 s")
                time.sleep(0.1)
            from learner.grpo.dispatcher import rendezvous_owner

            workers = {"w0", "w1"}
            # one resident scene per worker, as scene-hash routing gives a long-running fleet
            mine = {
                w: next(sc for sc in SCENES if rendezvous_owner(sc, workers) == w)
                for w in sorted(workers)
            }
            scenes = [mine["w0"], mine["w1"]]

            def job(k: int) -> RolloutJob:
                sc = scenes[k % 2]
                return RolloutJob(
                    job_id=f"b{k}",
                    iteration=0,
                    seed=100 + k,
                    task=task,
                    scene_id=sc,
                    scene_hash=sc,
                    group_size=group,
                    group_indices=tuple(range(group)),
                    policy_version=0,
                    prefix_len=3,
                    sample=True,
                )

            def run_jobs(ks: list[int]) -> list[RolloutResult]:
                for k in ks:
                    owner = rendezvous_owner(scenes[k % 2], workers)
                    put_message(s, keys.jobs(owner), sign_job(job(k), signer), auth)
                return [
                    decode(results.get(timeout=600), RolloutResult) for _ in range(len(ks) * group)
                ]

            run_jobs([-2, -1])  # warm-up, not timed: scene builds, first model calls
            t0, cpu0 = time.perf_counter(), _cpu_s(procs)
            got = run_jobs(list(range(jobs_n)))
            wall, cpu = time.perf_counter() - t0, _cpu_s(procs) - cpu0
            time.sleep(2.5)  # one status period, so the server's last counters arrive
    finally:
        for p in procs:
            p.send_signal(2)
        for p in procs:
            p.wait(timeout=30)
        logs.close()
    decisions = sum(len(r.events) for r in got)
    server = statuses.get("s0")
    return {
        "authenticated": authenticate,
        "decisions": decisions,
        "wall_s": wall,
        "decisions_per_s": decisions / wall,
        "fleet_cpu_s_per_decision": cpu / decisions,  # all fleet processes, user + system
        "episodes": len(got),
        "scenes": scenes,
        "server_batch": {
            k: server.metrics.get(k) for k in ("mean_batch", "p50_batch", "max_batch", "batches")
        }
        if server
        else None,
    }


def _cpu_s(procs: list[subprocess.Popen]) -> float:
    """CPU seconds (user + system) the processes used so far (Linux ``/proc``; 0 elsewhere).

    Less sensitive than throughput to what else the machine runs.
    """
    total = 0.0
    for p in procs:
        try:
            fields = Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime
    return total


def _best(runs: list[dict], authenticated: bool, key: str, pick) -> float:
    """The least disturbed of the runs of one mode (``pick``: max throughput, min CPU)."""
    return pick(r[key] for r in runs if r["authenticated"] == authenticated)


def _keep_status(store: dict, body: bytes) -> None:
    try:
        rec = decode(body, StatusRecord)
        store[rec.process_id] = rec
    except ValueError:
        pass


def _auth_cost(cfg: NavrlConfig, group: int, steps: int, reps: int = 200) -> dict[str, Any]:
    """Seal + open (wall seconds) of each message kind at the bench's sizes, measured alone.

    Per decision: one request and one reply per lockstep step carry ``group`` decisions,
    and each episode's result (``steps`` decisions of frames) is sealed and opened once.
    """
    h, w = cfg.sim.image_height, cfg.sim.image_width
    rng = np.random.default_rng(0)
    request = InferenceRequest(
        request_id="r" * 32,
        worker_id="w0",
        episode_ids=tuple(f"w0-abcdef01-{g}" for g in range(group)),
        step_index=np.ones(group, np.int32),
        frames=rng.integers(0, 256, (group, h, w, 3), dtype=np.uint8),
        instructions=("",) * group,
        prefix_len=3,
        sample=True,
        finished_episodes=(),
    )
    reply = InferenceReply(
        "r" * 32, 3, np.ones((group, 5), np.int32), np.full((group, 5), -1.0, np.float32), ""
    )
    result = RolloutResult(
        job_id="it0-0-7", iteration=0, seed=7, group_index=0, worker_id="w0", task="vln",
        scene_hash="0" * 16, instruction="go to the chair", tokens=np.ones((steps, 5), np.int32),
        logprobs=np.full((steps, 5), -1.0, np.float32),
        policy_versions=np.zeros(steps, np.int64), events=np.zeros(steps, np.uint8),
        frames=rng.integers(0, 256, (steps, h, w, 3), dtype=np.uint8), metrics={"sr": 1.0},
        reward=1.0, reward_terms={"r": 1.0}, success=True,
    )  # fmt: skip
    key = b"bench key"
    sender = FleetAuth(key, "navrl", "sim_worker/w0", clock=time.time)
    out: dict[str, Any] = {}
    for name, msg in (("request", request), ("reply", reply), ("result", result)):
        body = encode(msg)
        receiver = FleetAuth(key, "navrl", "infer_server/s0")
        t0 = time.perf_counter()
        for _ in range(reps):
            receiver.open("navrl/k", sender.seal("navrl/k", body))
        out[f"{name}_bytes"] = len(body)
        out[f"{name}_s"] = (time.perf_counter() - t0) / reps
    out["per_decision_s"] = (out["request_s"] + out["reply_s"]) / group + out["result_s"] / steps
    return out


def _baseline(
    cfg, ckpt, tok_path, n_envs: int, task: str, decisions: int, scenes: list[str]
) -> dict[str, Any]:
    import gymnasium as gym

    from learner.eval.evaluate import ENV_IDS
    from rl_service.policy import load_policy

    policy, tok = load_policy(ckpt), RVQTokenizer.load(tok_path)
    vocab = policy.vocab
    fns = [
        lambda i=i: gym.make(ENV_IDS[task], scene_id=SCENES[i % len(SCENES)], config=cfg)
        for i in range(n_envs)
    ]
    venv = gym.vector.AsyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    obs, _ = venv.reset(seed=list(range(n_envs)))
    caches = [dict() for _ in range(n_envs)]
    steps = [0] * n_envs
    instr = list(obs["instruction"])
    stop_idx = vocab.reserved("stop")
    done_n, t0 = 0, time.perf_counter()
    gen = torch.Generator().manual_seed(0)
    while done_n < decisions:
        with torch.no_grad():
            feats = policy.encode_frames(torch.from_numpy(obs["rgb"]))
            inputs = []
            for i in range(n_envs):
                caches[i][steps[i]] = feats[i]
                inputs.append(EpisodeInput(instr[i], caches[i], steps[i]))
            tokens, _ = policy.sample(policy.context(inputs), 5, False, gen)
        actions = {
            "waypoints": np.zeros((n_envs, 10, 3), np.float32),
            "stop": np.zeros(n_envs, np.int64),
        }
        for i, t in enumerate(tokens.numpy()):
            d = vocab.decode_decision(t)
            actions["waypoints"][i] = tok.decode_waypoints(np.asarray([d.codes]))[0]
            actions["stop"][i] = int(d.apos == stop_idx or d.opos == stop_idx)
        obs, _, term, trunc, _ = venv.step(actions)
        done_n += n_envs
        for i in range(n_envs):
            steps[i] += 1
            if term[i] or trunc[i]:  # SAME_STEP: obs[i] is already the next episode's first
                caches[i], steps[i], instr[i] = {}, 0, obs["instruction"][i]
    wall = time.perf_counter() - t0
    venv.close()
    return {"decisions": done_n, "wall_s": wall, "decisions_per_s": done_n / wall, "envs": n_envs}


def _alone(cfg, ckpt, tok_path, batch: int, task: str) -> dict[str, float]:
    """Per-decision CPU cost of simulator, inference and transport, each measured alone."""
    from rl_service.policy import load_policy
    from sim_worker.episode_sim import MujocoEpisodeSim

    sim = MujocoEpisodeSim(cfg)
    sim.load_scene(SCENES[0])
    frame, _ = sim.reset(task, 1)
    tok = RVQTokenizer.load(tok_path)
    wp = tok.decode_waypoints(np.zeros((1, 3), np.int64))[0]
    n, t0 = 0, time.process_time()
    while n < 200:
        step = sim.execute(wp, False)
        n += 1
        if step.done:
            sim.reset(task, n)
    sim_s = (time.process_time() - t0) / n
    policy = load_policy(ckpt)
    frames = torch.zeros(batch, 96, 96, 3, dtype=torch.uint8)
    with torch.no_grad():
        f = policy.encode_frames(frames)
        inputs = [EpisodeInput("go to the chair", {0: f[i]}, 0) for i in range(batch)]
        t0, reps = time.process_time(), 5
        for _ in range(reps):
            policy.sample(policy.context(inputs), 5, False)
    infer_s = (time.process_time() - t0) / (reps * batch)
    # transport: a request of `batch` frames to an echo queryable and back, through a router
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    payload = np.zeros((batch, 96, 96, 3), np.uint8).tobytes()
    with (
        open_session(cfg.transport, mode="router", listen=[ep], connect=[]),
        open_session(cfg.transport, mode="client", connect=[ep], listen=[]) as a,
        open_session(cfg.transport, mode="client", connect=[ep], listen=[]) as b,
    ):

        def echo(q):
            with q:
                q.reply(q.key_expr, b"x" * 200)

        a.declare_queryable("bench/echo", echo)
        for _reply in b.get("bench/echo", payload=payload, timeout=5):
            pass
        t0w, t0, reps = time.perf_counter(), time.process_time(), 50
        for _ in range(reps):
            for _reply in b.get("bench/echo", payload=payload, timeout=5):
                pass
        transport_cpu = (time.process_time() - t0) / (reps * batch)
        transport_wall_ms = 1e3 * (time.perf_counter() - t0w) / reps
    return {
        "sim_s": sim_s,
        "infer_s": infer_s,
        "transport_s": transport_cpu,
        "zenoh_round_trip_ms": transport_wall_ms,
        "zenoh_overhead_ms_per_decision": transport_wall_ms / batch,
    }


def run(
    cfg: NavrlConfig, sets: list[str], group: int = 4, jobs: int = 6, task: str = "objectnav"
) -> dict[str, Any]:
    """Run the three measurements in one process (see the module docstring)."""
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        ckpt, tok = _assets(cfg, d)
        # on, off, off, on: neither mode gets only the quiet or only the busy part of the run
        runs = [
            _fleet(cfg, sets, ckpt, tok, jobs, group, task, d, authenticate=on)
            for on in (True, False, False, True)
        ]
        fleet, plain = runs[0], runs[1]
        base = _baseline(cfg, ckpt, tok, 2 * group, task, fleet["decisions"], fleet["scenes"])
        alone = _alone(cfg, ckpt, tok, group, task)
    steps = max(1, round(fleet["decisions"] / max(1, fleet["episodes"])))
    auth = _auth_cost(cfg, group, steps)
    cores = os.cpu_count() or 1
    per = alone["sim_s"] + alone["infer_s"] + alone["transport_s"]
    bound = cores / per
    parts = {
        "simulator": alone["sim_s"],
        "inference": alone["infer_s"],
        "transport": alone["transport_s"],
    }
    return {
        "bench": "e2e",
        "task": task,
        "group_size": group,
        "jobs": jobs,
        "cores": cores,
        "fleet": fleet,
        "fleet_unauthenticated": plain,
        "authentication": {
            "seal_open_s": auth,
            "per_decision_s": auth["per_decision_s"],
            "share_of_fleet_decision_time": auth["per_decision_s"] * fleet["decisions_per_s"],
            "share_of_cpu_decision_cost": auth["per_decision_s"] / per,
            "fleet_runs": [
                {k: r[k] for k in ("authenticated", "decisions_per_s", "fleet_cpu_s_per_decision")}
                for r in runs
            ],
            "fleet_on_vs_off": _best(runs, True, "decisions_per_s", max)
            / _best(runs, False, "decisions_per_s", max),
            "fleet_cpu_on_vs_off": _best(runs, True, "fleet_cpu_s_per_decision", min)
            / _best(runs, False, "fleet_cpu_s_per_decision", min),
        },
        "baseline_async_vector_env": base,
        "fleet_vs_baseline": fleet["decisions_per_s"] / base["decisions_per_s"],
        "cpu_cost_per_decision_s": parts,
        "cpu_bound_decisions_per_s": bound,
        "fleet_fraction_of_bound": fleet["decisions_per_s"] / bound,
        "zenoh_overhead_ms_per_decision": alone["zenoh_overhead_ms_per_decision"],
        "zenoh_round_trip_ms": alone["zenoh_round_trip_ms"],
        "bottleneck": max(parts, key=parts.get),
        "inference_batch_sizes": fleet["server_batch"],
    }


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(run(NavrlConfig(), []), indent=2))
