"""The distributed service end to end: real processes over zenoh on loopback.

A router, one inference server, two simulator workers and a learner run as separate
processes for one GRPO iteration of a tiny config with a randomly initialised tiny policy;
then the fleet is stopped with SIGINT and must exit cleanly. Also: the inference server
answers garbage / wrong-version / oversized requests with error replies and keeps serving,
and rejects an unsigned weight update; a worker with the wrong tokenizer refuses its jobs,
which run elsewhere, and a job that always fails is dropped and its seed quarantined.
"""

import hashlib
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from learner.grpo.pool import PoolEntry, save_pool
from rl_service.app.fleet.programs import (
    infer_server_argv,
    learner_argv,
    navrl_argv,
    sim_worker_argv,
)
from rl_service.net.transport import free_port
from rl_service.tokens.motion import synthetic_chunks
from rl_service.tokens.rvq import RVQTokenizer
from tests.fakes import LEARNER
from tests.fleet import KEY, SETS, Fleet, StatusWatch, Tap, spawn, start_router
from tests.fleet import scene_hash as _scene_hash


def test_one_iteration_over_real_processes_and_clean_shutdown(assets, tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "NAVRL_FLEET_KEY": KEY, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    logs = {n: open(tmp_path / f"{n}.log", "w") for n in ("router", "infer", "w0", "w1", "learner")}
    procs = {"router": start_router(ep, env, logs["router"])}
    try:
        ckpt = assets / "sft.safetensors"
        procs["infer"] = spawn(infer_server_argv("s0", ckpt, ep, sets=SETS), env, logs["infer"])
        for w in ("w0", "w1"):
            argv = sim_worker_argv(w, assets / "rvq.safetensors", ep, sets=SETS)
            procs[w] = spawn(argv, env, logs[w])
        run = tmp_path / "run"
        argv = learner_argv(run, ckpt, assets / "pool.json", ep, sets=SETS, iterations=1)
        procs["learner"] = spawn(argv, env, logs["learner"])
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
    from rl_service.net.messages import (
        InferenceReply,
        InferenceRequest,
        WeightChunk,
        decode,
        encode,
    )
    from rl_service.net.signing import LearnerSigner
    from rl_service.net.weights import split_weights
    from rl_service.policy import load_policy

    service = InferenceService(load_policy(assets / "sft.safetensors"), LEARNER.verifier)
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
    from rl_service.net.messages import SCHEMA_VERSION

    here = b"\xa6schema" + bytes([SCHEMA_VERSION])  # msgpack: "schema", positive fixint
    assert raw.count(here) == 1
    wrong_version = raw.replace(here, b"\xa6schema\x63")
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
        signature="",
        data=payload,
    )
    assert service.offer_weights(unsigned) is False and service.stats.weight_rejections == 1
    (bad,) = split_weights(payload, 6, LearnerSigner.generate())  # not the learner's
    assert service.offer_weights(bad) is False and service.stats.weight_rejections == 2
    from safetensors.torch import save

    state = save({k: v.contiguous() for k, v in service.policy.model.state_dict().items()})
    for chunk in split_weights(state, 7, LEARNER, chunk_bytes=50_000):
        service.offer_weights(chunk)
    assert service.apply_pending_weights() and service.policy.policy_version == 7


def test_inference_server_samples_at_its_temperature(assets):
    from inference_server.service import InferenceService
    from rl_service.net.messages import InferenceReply, InferenceRequest, decode, encode
    from rl_service.policy import load_policy

    frames = np.random.default_rng(0).integers(0, 256, (1, 96, 96, 3), dtype=np.uint8)

    def ask(service, episode: str, sample: bool) -> InferenceReply:
        req = InferenceRequest(
            request_id=episode,
            worker_id="w",
            episode_ids=(episode,),
            step_index=np.zeros(1, np.int32),
            frames=frames,
            instructions=("go",),
            prefix_len=3,
            sample=sample,
            finished_episodes=(),
        )
        (reply,) = [decode(r, InferenceReply) for r in service.handle([encode(req)])]
        return reply

    policy = load_policy(assets / "sft.safetensors")
    greedy = ask(InferenceService(policy), "g", sample=False)
    cold = InferenceService(policy, temperature=0.0)  # T 0: every request decodes greedily
    assert np.array_equal(ask(cold, "c", sample=True).tokens, greedy.tokens)
    warm = InferenceService(policy, temperature=0.5, seed=1)
    reply = ask(warm, "w", sample=True)
    ctx = policy.context([policy_input(policy, frames, "go")])  # the server's, for step 0
    import torch

    with torch.no_grad():
        want = policy.logprobs(ctx, torch.from_numpy(reply.tokens.astype(np.int64)), 0.5)
        at_one = policy.logprobs(ctx, torch.from_numpy(reply.tokens.astype(np.int64)))
    assert np.allclose(reply.logprobs, want.numpy(), atol=1e-5)  # the tempered log-probs
    assert not np.allclose(reply.logprobs, at_one.numpy(), atol=1e-3)  # not those at T 1
    with pytest.raises(ValueError, match="temperature"):
        InferenceService(policy, temperature=-1.0)


def policy_input(policy, frames: np.ndarray, instruction: str):
    import torch

    from rl_service.policy import EpisodeInput

    with torch.no_grad():
        feats = policy.encode_frames(torch.from_numpy(frames))
    return EpisodeInput(instruction, {0: feats[0]}, 0)


def test_kill_9_of_a_worker_mid_iteration_still_yields_every_group_once(assets, tmp_path):
    from rl_service.config import load_config
    from rl_service.net.keys import Keys
    from rl_service.net.messages import RolloutJob

    fleet = Fleet(assets, tmp_path)
    ns = Keys(load_config(None, fleet.sets).transport.namespace).namespace
    victim = None
    try:
        run = tmp_path / "run"
        # the trigger is the first job put to a worker, seen on the wire as that worker gets
        # it: the worker is killed with the job in hand (its first scene still to build, 6
        # decisions to run), on a quiet machine as on a loaded one (not a status period,
        # which a quiet machine's job can finish within)
        jobs = Tap(fleet.ep, f"{ns}/jobs/*", RolloutJob, sets=fleet.sets)
        learner = fleet.learner(run, 1)
        key, job = jobs.wait(lambda key, job: job.iteration == 0, 120)
        victim = key.rsplit("/", 1)[1]
        fleet.procs[victim].kill()
        jobs.close()
        assert learner.wait(timeout=150) == 0, fleet.log("learner")
        rec = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
        assert rec["episodes"] == 4  # B x G = 2 x 2, each exactly once
        # the victim's job was re-dispatched: the learner saw it leave and sent the job on
        learner_log = (tmp_path / "learner.log").read_text()
        assert f"sim_worker {victim} left" in learner_log, fleet.log("learner")
        assert rec["redispatches"] >= 1, (job.job_id, rec)
    finally:
        codes = fleet.stop()
    survivors = {k: v for k, v in codes.items() if k != victim}
    assert set(survivors.values()) == {0}, survivors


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


def test_refused_and_failing_jobs_neither_stall_nor_poison_the_run(assets, tmp_path):
    """The owner of a good scene has the wrong tokenizer: it refuses, the other worker runs
    the job. A job for a scene that cannot exist fails everywhere: after
    learner.max_job_attempts it is dropped with its group, and its seed is never drawn again,
    also not by a restarted learner."""
    from learner.grpo.dispatcher import rendezvous_owner

    good = ["apartment-train-0000", "house-train-0000"]
    wrong_owner = rendezvous_owner(_scene_hash(good[0]), {"w0", "w1"})
    other = RVQTokenizer.fit(synthetic_chunks(1000, seed=5), codebook_size=16, iters=2)
    other.save(tmp_path / "other_rvq.safetensors")
    entries = [
        PoolEntry("objectnav", s, _scene_hash(s), 7 + i, 1, 2)
        for i, s in enumerate([*good, "nowhere-train-0000"])
    ]
    save_pool(entries, tmp_path / "pool.json")
    fleet = Fleet(assets, tmp_path, tokenizers={wrong_owner: tmp_path / "other_rvq.safetensors"})
    try:
        seen: set[str] = set()  # both workers alive first, so the good job meets its owner
        watch = StatusWatch(fleet.ep)
        watch.wait(
            lambda r: r.role == "sim_worker" and not seen.add(r.process_id) and len(seen) == 2, 120
        )
        watch.close()
        run = tmp_path / "run"
        three = ["learner.grpo.batch_seeds=3"]  # all three entries in iteration 1
        learner = fleet.learner(run, 1, pool=tmp_path / "pool.json", sets=three)
        assert learner.wait(timeout=150) == 0, fleet.log("learner")
        rec = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
        assert rec["episodes"] == 4 and rec["dropped_jobs"] == 1, rec  # 2 good groups x G 2
        (dropped,) = rec["dropped"]
        assert dropped.startswith("objectnav/nowhere-train-0000/9: 3 failed attempts")
        assert "scene id: expected" in dropped and "w0" in dropped and "w1" in dropped
        assert rec["job_failures"] >= 4  # 3 for the bad scene, >= 1 refusal of the good one
        assert "RVQ codebook hash" in fleet.log(wrong_owner)  # the worker says why it refused
        state = json.loads((run / "learner_state.json").read_text())
        assert state["quarantined"] == ["objectnav/nowhere-train-0000/9"]
        assert "quarantined: not drawn again" in fleet.log("learner")
        # restarted with B = 2: only the two good seeds are left to draw, every time
        learner = fleet.learner(run, 2, pool=tmp_path / "pool.json")
        assert learner.wait(timeout=150) == 0, fleet.log("learner")
        rec = json.loads((run / "metrics.jsonl").read_text().splitlines()[1])
        assert rec["iteration"] == 2 and rec["dropped_jobs"] == 0 and rec["episodes"] == 4
    finally:
        codes = fleet.stop()
    assert set(codes.values()) == {0}, codes


def test_navrl_up_runs_one_iteration_and_down_stops_cleanly(assets, tmp_path):
    import yaml

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    run = tmp_path / "run"
    data = yaml.safe_load(Path("deploy/configs/fleet_tiny.yaml").read_text())
    data["fleet"].update(
        run_dir=str(run),
        router=ep,
        sft_checkpoint=str(assets / "sft.safetensors"),
        tokenizer=str(assets / "rvq.safetensors"),
        pool=str(assets / "pool.json"),
    )
    cfg_file = tmp_path / "fleet.yaml"
    cfg_file.write_text(yaml.safe_dump(data))
    env = {**os.environ, "NAVRL_FLEET_KEY": KEY}
    try:  # navrl down runs whatever happens: a timed-out up may have started programs
        up = subprocess.run(
            navrl_argv("up", cfg_file, "--iterations", "1"),
            env=env,
            capture_output=True,
            text=True,
            timeout=240,  # a hang guard: at load 13 up's start-up checks took over 60 s
        )
        assert up.returncode == 0, up.stderr
        conf = (run / "supervisord.conf").read_text()
        for program in ("router", "infer0", "worker0", "worker1", "learner"):
            assert f"[program:{program}]" in conf
        assert "autorestart=true" in conf and "stopsignal=INT" in conf
        # up returns once every program has started; a 1-iteration learner may be done by
        # then (its status record gone by), so its rows are read from the run folder
        metrics = run / "metrics.jsonl"
        deadline = time.monotonic() + 150
        while not (metrics.is_file() and metrics.read_text().strip()):
            assert time.monotonic() < deadline, "no metrics row within 150 s"
            time.sleep(0.5)
        rows = [json.loads(line) for line in metrics.read_text().splitlines()]
        assert [r["iteration"] for r in rows] == [1] and rows[0]["episodes"] == 4
        # the weights name the run id navrl up gave every program
        epoch = json.loads((run / "epoch.json").read_text())
        assert epoch["run_id"] == (run / "run_id").read_text().strip()
    finally:
        down = subprocess.run(
            navrl_argv("down", run),
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert down.returncode == 0, down.stderr
    log = (run / "logs" / "supervisord.log").read_text()
    for program in ("router", "infer0", "worker0", "worker1"):
        assert f"stopped: {program} (exit status 0)" in log, log[-2000:]
    # the learner exits by itself after its iterations, or is stopped cleanly by down
    assert (
        "exited: learner (exit status 0; expected)" in log
        or "stopped: learner (exit status 0)" in log
    ), log[-2000:]
