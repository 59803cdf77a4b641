"""``navrl bench e2e``: the fleet over zenoh against a single-process vector-env baseline.

Fleet: a router, 2 simulator workers and 1 inference server as separate processes; the
bench acts as the learner's dispatcher and sends rollout jobs (G rollouts each) and counts
decisions per second until every result is back. Baseline, in the same run: the same
simulators in ``gymnasium.vector.AsyncVectorEnv`` (2 G envs, one subprocess each) with the
same policy called once per step on the whole batch. Also measured alone, in the same run:
the per-decision CPU cost of the simulator, of inference at the fleet's batch size, and of
the zenoh round trip, giving the bound ``cores / (sim + infer + transport)``. The report
names the bottleneck and the inference batch-size distribution.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rl_service.config import NavrlConfig
from rl_service.keys import Keys
from rl_service.messages import RolloutJob, RolloutResult, StatusRecord, decode
from rl_service.policy import EpisodeInput, NavVLM, TorchPolicy, save_policy
from rl_service.rvq import RVQTokenizer
from rl_service.tokens import Vocabulary
from rl_service.transport import free_port, open_session, put_message

SCENES = (
    "apartment-train-0000",
    "house-train-0000",
    "commercial-train-0000",
    "institution-train-0000",
    "outdoor-train-0000",
    "apartment-train-0001",
)


def _assets(cfg: NavrlConfig, d: Path) -> tuple[Path, Path]:
    from rl_service.motion import synthetic_chunks

    tok = RVQTokenizer.fit(
        synthetic_chunks(3000), codebook_size=cfg.rvq.codebook_size, iters=3, refine_rounds=0
    )
    tok.save(d / "rvq.safetensors")
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(0)
    policy = TorchPolicy(NavVLM.from_preset(cfg.policy.preset, vocab.size), vocab, cfg.history)
    save_policy(policy, d / "policy.safetensors", tok.codebook_hash)
    return d / "policy.safetensors", d / "rvq.safetensors"


def _fleet(cfg, sets, ckpt, tok, jobs_n: int, group: int, task: str, d: Path) -> dict[str, Any]:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    base = [sys.executable, "-m", "rl_service.cli"]
    setargs = [x for s in sets for x in ("--set", s)]
    procs = [
        subprocess.Popen(
            [*base, "router", "--listen", ep, *setargs],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
    ]
    procs[0].stdout.readline()  # "listening"
    logs = open(d / "fleet.log", "w")
    procs.append(
        subprocess.Popen(
            [
                *base,
                "infer-server",
                "--id",
                "s0",
                "--checkpoint",
                str(ckpt),
                "--connect",
                ep,
                *setargs,
            ],
            env=env,
            stdout=logs,
            stderr=subprocess.STDOUT,
        )
    )
    for w in ("w0", "w1"):
        procs.append(
            subprocess.Popen(
                [
                    *base,
                    "sim-worker",
                    "--id",
                    w,
                    "--tokenizer",
                    str(tok),
                    "--connect",
                    ep,
                    *setargs,
                ],
                env=env,
                stdout=logs,
                stderr=subprocess.STDOUT,
            )
        )
    keys = Keys(cfg.transport.namespace)
    results: queue.Queue = queue.Queue()
    statuses: dict[str, StatusRecord] = {}
    alive: queue.Queue = queue.Queue()
    try:
        with open_session(cfg.transport, mode="client", connect=[ep], listen=[]) as s:
            s.declare_subscriber(keys.results(), lambda m: results.put(bytes(m.payload.to_bytes())))
            s.declare_subscriber(keys.status_all(), lambda m: _keep_status(statuses, m))
            s.liveliness().declare_subscriber(
                keys.alive_all(), lambda m: alive.put(str(m.key_expr)), history=True
            )
            seen: set[str] = set()
            while len(seen) < 3:  # both workers and the server announced themselves
                seen.add(alive.get(timeout=120))
            from learner.dispatcher import rendezvous_owner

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
                    put_message(s, keys.jobs(rendezvous_owner(scenes[k % 2], workers)), job(k))
                return [
                    decode(results.get(timeout=600), RolloutResult) for _ in range(len(ks) * group)
                ]

            run_jobs([-2, -1])  # warm-up, not timed: scene builds, first model calls
            t0 = time.perf_counter()
            got = run_jobs(list(range(jobs_n)))
            wall = time.perf_counter() - t0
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
        "decisions": decisions,
        "wall_s": wall,
        "decisions_per_s": decisions / wall,
        "episodes": len(got),
        "scenes": scenes,
        "server_batch": {
            k: server.metrics.get(k) for k in ("mean_batch", "p50_batch", "max_batch", "batches")
        }
        if server
        else None,
    }


def _keep_status(store: dict, sample) -> None:
    try:
        rec = decode(bytes(sample.payload.to_bytes()), StatusRecord)
        store[rec.process_id] = rec
    except ValueError:
        pass


def _baseline(
    cfg, ckpt, tok_path, n_envs: int, task: str, decisions: int, scenes: list[str]
) -> dict[str, Any]:
    import gymnasium as gym

    from learner.evaluate import ENV_IDS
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
        fleet = _fleet(cfg, sets, ckpt, tok, jobs, group, task, d)
        base = _baseline(cfg, ckpt, tok, 2 * group, task, fleet["decisions"], fleet["scenes"])
        alone = _alone(cfg, ckpt, tok, group, task)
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
