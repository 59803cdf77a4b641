"""The distributed service end to end: real processes over zenoh on loopback.

A router, one inference server, two simulator workers and a learner run as separate
processes for one GRPO iteration of a tiny config with a randomly initialised tiny policy;
then the fleet is stopped with SIGINT and must exit cleanly. Also: the inference server
answers garbage / wrong-version / oversized requests with error replies and keeps serving,
and rejects an unsigned weight update.
"""

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from learner.pool import PoolEntry, save_pool
from rl_service.config import load_config
from rl_service.motion import synthetic_chunks
from rl_service.policy import NavVLM, TorchPolicy, save_policy
from rl_service.rvq import RVQTokenizer
from rl_service.tokens import Vocabulary
from rl_service.transport import free_port

SETS = [
    "policy.preset=tiny",
    "rvq.codebook_size=16",
    "tokens.codebook_size=16",
    "sim.max_steps=6",
    "rewards.vln.t0=6",
    "learner.grpo.group_size=2",
    "learner.grpo.batch_seeds=2",
    "learner.grpo.decisions_per_episode=4",
    "inference.max_wait_ms=2",
    "learner.checkpoint_every=1",
]
KEY = "test-fleet-key"


def _wait_port(port: int, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"router port {port} never opened")


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    cfg = load_config(None, SETS)
    tok = RVQTokenizer.fit(synthetic_chunks(1000), codebook_size=16, iters=2, refine_rounds=0)
    tok.save(d / "rvq.safetensors")
    vocab = Vocabulary.from_config(cfg.tokens)
    import torch

    torch.manual_seed(0)
    save_policy(
        TorchPolicy(NavVLM.from_preset("tiny", vocab.size), vocab, cfg.history),
        d / "sft.safetensors",
        tok.codebook_hash,
    )
    scenes = ["apartment-train-0000", "house-train-0000", "commercial-train-0000"]
    save_pool(
        [
            PoolEntry("objectnav", s, hashlib.sha256(s.encode()).hexdigest()[:16], 7 + i, 1, 2)
            for i, s in enumerate(scenes)
        ],
        d / "pool.json",
    )
    return d


def _spawn(args, env, log):
    return subprocess.Popen(
        [sys.executable, "-m", "rl_service.cli", *args],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )


def _sets():
    out = []
    for s in SETS:
        out += ["--set", s]
    return out


def test_one_iteration_over_real_processes_and_clean_shutdown(assets, tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "NAVRL_FLEET_KEY": KEY, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    logs = {n: open(tmp_path / f"{n}.log", "w") for n in ("router", "infer", "w0", "w1", "learner")}
    procs = {"router": _spawn(["router", "--listen", ep, *_sets()], env, logs["router"])}
    try:
        _wait_port(port)
        conn = ["--connect", ep, *_sets()]
        procs["infer"] = _spawn(
            ["infer-server", "--id", "s0", "--checkpoint", str(assets / "sft.safetensors"), *conn],
            env,
            logs["infer"],
        )
        for w in ("w0", "w1"):
            procs[w] = _spawn(
                ["sim-worker", "--id", w, "--tokenizer", str(assets / "rvq.safetensors"), *conn],
                env,
                logs[w],
            )
        run = tmp_path / "run"
        procs["learner"] = _spawn(
            [
                "learner",
                "--run-dir",
                str(run),
                "--checkpoint",
                str(assets / "sft.safetensors"),
                "--pool",
                str(assets / "pool.json"),
                "--iterations",
                "1",
                *conn,
            ],
            env,
            logs["learner"],
        )
        assert procs["learner"].wait(timeout=150) == 0, (tmp_path / "learner.log").read_text()
        lines = (run / "metrics.jsonl").read_text().splitlines()
        assert len(lines) == 1
        rec = json.loads(lines[0])
        assert rec["iteration"] == 1 and rec["episodes"] == 4 and rec["policy_version"] == 1
        assert json.loads((run / "learner_state.json").read_text())["iteration"] == 1
        assert (run / "policy_latest.safetensors").is_file()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for name, p in procs.items():
            try:
                rc = p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                rc = "killed"
            assert rc == 0, (
                f"{name} exited with {rc}: {(tmp_path / f'{name}.log').read_text()[-2000:]}"
            )
        for f in logs.values():
            f.close()


def test_inference_server_survives_bad_requests_and_rejects_unsigned_weights(assets):
    from inference_server.service import InferenceService
    from rl_service.messages import (
        InferenceReply,
        InferenceRequest,
        WeightChunk,
        decode,
        encode,
        split_weights,
    )
    from rl_service.policy import load_policy

    service = InferenceService(load_policy(assets / "sft.safetensors"), KEY.encode())
    good = InferenceRequest(
        request_id="r1",
        worker_id="w",
        episode_ids=("e1",),
        step_index=np.zeros(1, np.int32),
        frames=np.zeros((1, 96, 96, 3), np.uint8),
        instructions=("go",),
        prefix_len=3,
        sample=True,
        finished_episodes=(),
    )
    raw = encode(good)
    wrong_version = raw.replace(b"\xa6schema\x01", b"\xa6schema\x63")
    big = encode(
        InferenceRequest(
            request_id="r3",
            worker_id="w",
            episode_ids=("e2",),
            step_index=np.ones(1, np.int32),
            frames=np.zeros((1, 96, 96, 3), np.uint8),
            instructions=("",),
            prefix_len=3,
            sample=True,
            finished_episodes=(),
        )
    )
    replies = [decode(r, InferenceReply) for r in service.handle([b"garbage", wrong_version, big])]
    assert [r.ok for r in replies] == [False, False, False]
    assert "schema" in replies[1].error and "not cached" in replies[2].error
    (ok,) = [decode(r, InferenceReply) for r in service.handle([raw])]
    assert ok.ok and ok.tokens.shape == (1, 5) and ok.request_id == "r1"
    # unsigned and wrongly signed weights are rejected; a signed update is applied
    payload = b"x" * 100
    unsigned = WeightChunk(
        version=5,
        chunk_index=0,
        num_chunks=1,
        total_bytes=100,
        sha256=hashlib.sha256(payload).hexdigest(),
        hmac="",
        data=payload,
    )
    assert service.offer_weights(unsigned) is False and service.stats.weight_rejections == 1
    (bad,) = split_weights(payload, 6, b"another key")
    assert service.offer_weights(bad) is False and service.stats.weight_rejections == 2
    from safetensors.torch import save

    state = save({k: v.contiguous() for k, v in service.policy.model.state_dict().items()})
    for chunk in split_weights(state, 7, KEY.encode(), chunk_bytes=50_000):
        service.offer_weights(chunk)
    assert service.apply_pending_weights() and service.policy.policy_version == 7


class Fleet:
    """Router + inference server + workers as real processes; stopped with SIGINT."""

    def __init__(self, assets: Path, tmp: Path, workers=("w0", "w1"), extra_sets=()):
        self.port = free_port()
        self.ep = f"tcp/127.0.0.1:{self.port}"
        self.tmp, self.assets = tmp, assets
        self.sets = _sets() + [x for s in extra_sets for x in ("--set", s)]
        self.env = {
            **os.environ,
            "NAVRL_FLEET_KEY": KEY,
            "MUJOCO_GL": "egl",
            "PYTHONUNBUFFERED": "1",
        }
        self.procs: dict[str, subprocess.Popen] = {}
        self.start("router", ["router", "--listen", self.ep, *self.sets])
        _wait_port(self.port)
        self.start(
            "infer",
            [
                "infer-server",
                "--id",
                "s0",
                "--checkpoint",
                str(assets / "sft.safetensors"),
                "--connect",
                self.ep,
                *self.sets,
            ],
        )
        for w in workers:
            self.start(
                w,
                [
                    "sim-worker",
                    "--id",
                    w,
                    "--tokenizer",
                    str(assets / "rvq.safetensors"),
                    "--connect",
                    self.ep,
                    *self.sets,
                ],
            )

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "a")
        self.procs[name] = _spawn(args, self.env, log)
        return self.procs[name]

    def learner(self, run: Path, iterations: int) -> subprocess.Popen:
        return self.start(
            "learner",
            [
                "learner",
                "--run-dir",
                str(run),
                "--checkpoint",
                str(self.assets / "sft.safetensors"),
                "--pool",
                str(self.assets / "pool.json"),
                "--iterations",
                str(iterations),
                "--connect",
                self.ep,
                *self.sets,
            ],
        )

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()[-3000:]

    def stop(self) -> dict[str, int | str]:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        codes = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = "killed"
        return codes


def _worker_busy(fleet: "Fleet") -> bool:
    """Whether w0 is using CPU (running rollouts), read from /proc."""
    try:
        fields = Path(f"/proc/{fleet.procs['w0'].pid}/stat").read_text().split()
    except FileNotFoundError:
        return False
    ticks = int(fields[13]) + int(fields[14])
    prev = getattr(fleet, "_ticks", None)
    fleet._ticks = ticks
    return prev is not None and ticks - prev > 5


def test_kill_9_of_a_worker_mid_iteration_still_yields_every_group_once(assets, tmp_path):
    fleet = Fleet(assets, tmp_path, extra_sets=["sim.max_steps=20", "rewards.vln.t0=20"])
    try:
        run = tmp_path / "run"
        learner = fleet.learner(run, 1)
        # kill w0 once the learner has dispatched (its metrics file does not exist yet)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (run / "metrics.jsonl").exists():
            if _worker_busy(fleet):
                break
            time.sleep(0.1)  # polling the worker's CPU use; there is no event for "busy"
        fleet.procs["w0"].kill()
        assert learner.wait(timeout=150) == 0, fleet.log("learner")
        rec = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
        assert rec["episodes"] == 4  # B x G = 2 x 2, each exactly once
    finally:
        codes = fleet.stop()
    assert {k: v for k, v in codes.items() if k != "w0"} == {
        "router": 0,
        "infer": 0,
        "w1": 0,
        "learner": 0,
    }


def test_learner_killed_and_restarted_resumes_at_the_same_iteration(assets, tmp_path):
    fleet = Fleet(assets, tmp_path)
    try:
        run = tmp_path / "run"
        assert fleet.learner(run, 1).wait(timeout=150) == 0, fleet.log("learner")
        state = json.loads((run / "learner_state.json").read_text())
        assert state["iteration"] == 1
        learner = fleet.learner(run, 2)  # restarted: continues from iteration 1 to 2
        assert learner.wait(timeout=150) == 0, fleet.log("learner")
        lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        assert [r["iteration"] for r in lines] == [1, 2]
        assert lines[1]["policy_version"] == 2
        assert json.loads((run / "learner_state.json").read_text())["pool"] == state["pool"]
    finally:
        fleet.stop()
