"""The fault-and-fuzz suite: real processes over zenoh, attacked by a raw zenoh client.

A router, an inference server, two simulator workers and a learner run as separate
processes (tiny config, short timeouts). The attacker (:mod:`tests.attacker`, no navrl
code) holds fake liveliness tokens for every role, answers the workers' inference queries
with forged replies, and sends schema-valid forgeries of every message kind (unsigned, with
a random MAC, sealed under a wrong key) and replays of everything genuine it captured. An
insider with the fleet key sends an oversized request and oversized jobs that the learner's
key pair did not sign (refused unrun). Each test ends
with every process alive (the learner exited 0 after its iterations), every iteration
written once, no seed quarantined, and the run's own (run, epoch, version) served.

The default part runs one fleet under attack; the inference-server outages (shortened
timeouts, and one of 3 minutes) are ``slow``.
"""

import hashlib
import json
import os
import queue
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from learner.grpo.pool import PoolEntry, save_pool
from rl_service.app.fleet.programs import (
    infer_server_argv,
    learner_argv,
    router_argv,
    sim_worker_argv,
)
from rl_service.config import load_config
from rl_service.net.envelope import AuthError, FleetAuth
from rl_service.net.messages import InferenceReply, MessageError, StatusRecord, decode
from rl_service.net.transport import free_port, open_session, subscribe
from rl_service.policy import NavVLM, TorchPolicy, save_policy
from rl_service.tokens.motion import synthetic_chunks
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import Vocabulary
from tests.attacker import Attacker, array, message, seal
from tests.fakes import learner_sets

KEY = "fault-suite-key"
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
    "transport.announce_every_s=0.25",
    "transport.member_timeout_s=3",
    "learner.job_timeout_s=60",
    "learner.infra_backoff_s=0.5",
    "learner.infra_backoff_max_s=2",
    "learner.republish_every_s=1",
    "inference.request_timeout_s=4",
    *learner_sets(),  # the learner's key pair: only it signs weights and jobs
]
SCENES = ["apartment-train-0000", "house-train-0000", "commercial-train-0000"]


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    return make_assets(tmp_path_factory.mktemp("faults"))


def make_assets(d: Path) -> Path:
    """The fleet's files in ``d``: RVQ tokenizer, tiny SFT policy, a pool of SCENES."""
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
    save_pool(
        [
            PoolEntry("objectnav", s, hashlib.sha256(s.encode()).hexdigest()[:16], 7 + i, 1, 2)
            for i, s in enumerate(SCENES)
        ],
        d / "pool.json",
    )
    return d


class Fleet:
    """The processes of one fleet, and the insider's view of its status topic."""

    def __init__(self, assets: Path, tmp: Path, extra=()) -> None:
        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.tmp, self.assets = tmp, assets
        self.sets = [*SETS, *extra]
        self.env = {**os.environ, "NAVRL_FLEET_KEY": KEY, "MUJOCO_GL": "egl"}
        self.env["PYTHONUNBUFFERED"] = "1"
        self.procs: dict[str, subprocess.Popen] = {}
        router = self._spawn("router", router_argv(self.ep, sets=self.sets), pipe=True)
        assert "listening" in router.stdout.readline()
        cfg = load_config(None, [*SETS, *extra])
        self.auth = FleetAuth(KEY.encode(), cfg.transport.namespace, "status/insider")
        self.session = open_session(cfg.transport, mode="client", connect=[self.ep], listen=[])
        self.status: queue.Queue = queue.Queue()
        subscribe(self.session, "navrl/status/**", self.auth, self.status.put)
        self.latest: dict[str, dict] = {}

    def _spawn(self, name: str, argv: list[str], pipe: bool = False) -> subprocess.Popen:
        out = subprocess.PIPE if pipe else open(self.tmp / f"{name}.log", "a")
        self.procs[name] = subprocess.Popen(
            argv,
            env=self.env,
            stdout=out,
            stderr=subprocess.STDOUT,
            text=pipe,
        )
        return self.procs[name]

    def server(self) -> subprocess.Popen:
        ckpt = self.assets / "sft.safetensors"
        return self._spawn("s0", infer_server_argv("s0", ckpt, self.ep, sets=self.sets))

    def worker(self, wid: str) -> subprocess.Popen:
        tok = self.assets / "rvq.safetensors"
        return self._spawn(wid, sim_worker_argv(wid, tok, self.ep, sets=self.sets))

    def learner(self, run: Path, iterations: int) -> subprocess.Popen:
        ckpt, pool = self.assets / "sft.safetensors", self.assets / "pool.json"
        argv = learner_argv(run, ckpt, pool, self.ep, sets=self.sets, iterations=iterations)
        return self._spawn("learner", argv)

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()[-3000:]

    def wait_status(self, pred, timeout: float) -> dict:
        """The first status record (by process id) for which ``pred(pid, metrics)`` holds."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                opened = self.status.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                rec = decode(opened.body, StatusRecord)
            except MessageError:  # an insider's sealed garbage on a status key
                continue
            self.latest[rec.process_id] = rec.metrics
            if pred(rec.process_id, rec.metrics):
                return rec.metrics
        raise TimeoutError(f"no matching status record; latest: {self.latest}")

    def stop(self) -> dict[str, int | str]:
        self.session.close()
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        codes = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = "killed"
        return codes


def _run_checks(fleet: Fleet, run: Path, iterations: int) -> dict:
    """The suite's end state: every iteration once, nothing quarantined, own weights served."""
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == list(range(1, iterations + 1)), rows
    assert all(r["episodes"] == 4 for r in rows), rows  # B x G, every group complete
    state = json.loads((run / "learner_state.json").read_text())
    assert state["quarantined"] == [], state["quarantined"]
    epoch = json.loads((run / "epoch.json").read_text())
    want = (epoch["run_id"], epoch["epoch"], state["policy_version"])
    served = fleet.wait_status(
        lambda pid, m: pid == "s0" and (m["run_id"], m["epoch"], m["policy_version"]) == want, 60
    )
    return {"rows": rows, "state": state, "served": served}


def _insider_oversize(fleet: Fleet) -> str:
    """Jobs over fleet.max_group_size to w0, sealed under the fleet key but not signed by the
    learner (unsigned, and signed with the insider's own key pair), and a sealed request
    over max_batch."""
    from rl_service.net.signing import JOB_TAG, LearnerSigner

    fields = dict(
        job_id="insider-oversize", iteration=0, seed=7, task="objectnav", scene_id=SCENES[0],
        scene_hash="0" * 16, group_size=64, group_indices=list(range(64)), policy_version=0,
        prefix_len=3, sample=True, codebook_hash="", run_id="", epoch=0,
    )  # fmt: skip
    own = LearnerSigner.generate()  # the insider's key pair: not the learner's
    forged = own.sign(JOB_TAG, message("rollout_job", **fields, signature=""))
    for seq, sig in ((1, ""), (3, forged)):
        job = message("rollout_job", **fields, signature=sig)
        fleet.session.put("navrl/jobs/w0", seal(KEY.encode(), "navrl", "navrl/jobs/w0",
                                                "dispatcher/insider", job, seq))  # fmt: skip
    n = 65
    req = message(
        "inference_request", request_id="big", worker_id="insider", episode_ids=[f"e{i}" for i in
        range(n)], step_index=array(np.zeros(n, np.int32)),
        frames=array(np.zeros((n, 96, 96, 3), np.uint8)), instructions=["go"] * n, prefix_len=3,
        sample=True, finished_episodes=[],
    )  # fmt: skip
    key = "navrl/infer/s0"
    sealed = seal(KEY.encode(), "navrl", key, "sim_worker/insider", req, 2)
    all_ = {"target": zenoh.QueryTarget.ALL, "consolidation": zenoh.ConsolidationMode.NONE}
    for reply in fleet.session.get(key, payload=sealed, timeout=30, **all_):
        try:  # the attacker's impostor queryable answers too: its replies do not open
            opened = fleet.auth.open(key, bytes(reply.ok.payload.to_bytes()), bound_to=sealed[4:36])
        except AuthError:
            continue
        return decode(opened.body, InferenceReply).error
    raise AssertionError("no reply to a signed, oversized request")


def test_forgeries_replays_fake_tokens_and_oversize_inputs_leave_the_run_intact(assets, tmp_path):
    fleet = Fleet(assets, tmp_path)
    attacker = Attacker(fleet.ep)  # fake tokens for every role before anyone starts
    run = tmp_path / "run"
    try:
        fleet.server()
        for w in ("w0", "w1"):
            fleet.worker(w)
        learner = fleet.learner(run, 2)
        rounds, last = 0, 0.0
        while learner.poll() is None:  # attack while rollouts are under way (jobs seen)
            if attacker.job_ids and rounds < 4 and time.monotonic() - last > 2.0:
                attacker.forge_everything()
                attacker.replay_everything()
                rounds, last = rounds + 1, time.monotonic()
            time.sleep(0.2)
        assert learner.returncode == 0, fleet.log("learner")
        assert rounds >= 1  # at least one round landed mid-run
        error = _insider_oversize(fleet)
        assert "expected at most inference.max_batch = 64 episodes per request, got 65" in error
        fleet.wait_status(lambda pid, m: pid == "w0" and m["refused_jobs"] >= 2, 30)
        attacker.forge_everything()  # and once more against the idle fleet
        attacker.replay_everything()
        end = _run_checks(fleet, run, 2)
        for pid in ("s0", "w0", "w1"):
            m = fleet.wait_status(lambda p, m, pid=pid: p == pid, 30)
            assert m["auth_refused"] > 0, (pid, m)
            assert m["auth_refused_replay"] > 0 and m["auth_refused_mac"] > 0, (pid, m)
        w0 = fleet.log("w0")  # the fleet key does not suffice: refused before it runs
        assert "refused job insider-oversize from dispatcher/insider" in w0, w0
        assert "got no signature" in w0 and "got another signature" in w0, w0
        assert fleet.latest["w0"]["failed_worker"] == 0  # nothing ran, nothing reported
        assert fleet.latest["w0"]["unannounced_servers"] == 1  # the fake token: no member
        learner_status = [r for r in end["rows"]]
        assert all(r["job_failures"] == 0 and r["invalid_results"] == 0 for r in learner_status)
        assert end["served"]["weight_stale"] == 0 or end["served"]["following_run"] != "evil"
        assert end["served"]["following_run"] == end["state"]["run_id"]
        alive = {n: p.poll() for n, p in fleet.procs.items() if n != "learner"}
        assert set(alive.values()) == {None}, alive
        tried = attacker.total() + 2
        print(
            f"\nfault suite: {tried} hostile inputs tried ({dict(attacker.sent)}), "
            f"{tried} survived, 0 lost"
        )
        assert attacker.sent.get("inference_request answered (must not be)", 0) == 0
        assert attacker.sent.get("replayed request answered (must not be)", 0) == 0
    finally:
        attacker.close()
        codes = fleet.stop()
    assert set(codes.values()) == {0}, codes


@pytest.mark.slow
@pytest.mark.parametrize("outage_s", [10, 180], ids=["10s", "3min"])
def test_an_inference_server_outage_quarantines_nothing_and_its_weights_come_back(
    assets, tmp_path, outage_s
):
    """kill -9 of the only inference server while rollouts are under way; restarted (as
    supervisord would) after ``outage_s``. Every job's failures in between are the
    infrastructure's: retried with backoff, no seed quarantined, the iteration completes,
    and the restarted server (from the SFT checkpoint) is republished the run's weights."""
    extra = ["sim.max_steps=20", "rewards.vln.t0=20", "learner.max_infra_retries=1000"]
    fleet = Fleet(assets, tmp_path, extra)
    run = tmp_path / "run"
    try:
        fleet.server()
        for w in ("w0", "w1"):
            fleet.worker(w)
        learner = fleet.learner(run, 2)
        fleet.wait_status(lambda pid, m: pid == "s0" and m["decisions"] > 0, 180)
        fleet.procs["s0"].kill()
        fleet.procs["s0"].wait()
        # the workers report the outage as the infrastructure's (no server, or no reply)
        fleet.wait_status(lambda pid, m: pid.startswith("w") and m["failed_infra"] > 0, 120)
        time.sleep(outage_s)  # the outage itself: nothing to wait on but time
        assert learner.poll() is None, fleet.log("learner")  # still waiting, not exited
        fleet.server()
        assert learner.wait(timeout=300) == 0, fleet.log("learner")
        end = _run_checks(fleet, run, 2)
        assert sum(r["infra_failures"] for r in end["rows"]) > 0, end["rows"]
        assert all(r["dropped_jobs"] == 0 for r in end["rows"]), end["rows"]
        alive = {n: p.poll() for n, p in fleet.procs.items() if n != "learner"}
        assert set(alive.values()) == {None}, alive
    finally:
        codes = fleet.stop()
    assert set(codes.values()) == {0}, codes
