"""deploy/slurm/navrl_fleet.sbatch under a real Slurm: sbatch, scancel and a requeue.

A local cluster of Debian's slurm-wlm (``deploy/slurm/local_cluster.sh``: its own munged,
slurmctld and slurmd in a temporary folder; ``./setup.sh slurm`` installs them) runs the batch
script with the tiny fleet (tiny policy, 2 seeds x 2 rollouts of 6 decisions per iteration)
and checks what a lab's cluster would do with it:

- one node (``--nodes=1``: node 0 runs the workers too) trains its iterations: node 0's
  metrics.jsonl holds each iteration once and the job COMPLETES;
- ``scancel`` of a running job stops every program cleanly: each node's ``navrl down`` ran
  (supervisord shut its programs down), and no process of the job is left, supervisord and
  its programs included (they are daemons outside Slurm's process tracking);
- a node loss (its slurmd, slurmstepds and every process of the job SIGKILLed at once): Slurm
  marks the node DOWN and requeues the job (same job id, same run folder); once the slurmd is
  back (ReturnToService=2) the job starts again, the learner resumes from its saved state,
  and metrics.jsonl holds every iteration exactly once, those after the loss in a new epoch
  that starts at the saved iteration;
- two nodes, each slurmd in a network namespace of its own (veth between them): node 0 runs
  router, inference server and learner, node 1 a router connected to node 0's and workers;
  the job trains its iterations.

The cluster tests are ``slow`` and need root, slurm-wlm and munge; they skip with the reason
where those are missing or the daemons do not come up. One fast test checks the dry run of a
one-node job (node 0's roles include the workers) under the stand-in ``srun``. The
measurements (iterations, seconds, what scancel and the requeue did) go to
``<tmp>/slurm_measurements.json`` and are printed (``pytest -s``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml

from rl_service.config import load_config
from rl_service.net.transport import free_port

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "deploy" / "slurm" / "navrl_fleet.sbatch"
CLUSTER = ROOT / "deploy" / "slurm" / "local_cluster.sh"
BASE = ROOT / "deploy" / "configs" / "multihost_a.yaml"
PY = sys.executable  # the venv's python: NAVRL_PYTHON of the job
FAST = {  # the multi-host test's timings: a lost member goes after 2 s, a request after 4 s
    "transport": {"announce_every_s": 0.5, "member_timeout_s": 2.0},
    "inference": {"request_timeout_s": 4.0},
}
MEASURED: dict[str, dict] = {}


def _why_no_slurm() -> str:
    if os.geteuid() != 0:
        return "a local Slurm cluster needs root (slurmd, munged)"
    path = f"{os.environ.get('PATH', '')}:/usr/sbin:/sbin"
    missing = [
        b for b in ("munged", "slurmctld", "slurmd", "sbatch") if not shutil.which(b, path=path)
    ]
    if missing:
        return f"no {', '.join(missing)} here (install them: ./setup.sh slurm)"
    return ""


WHY = _why_no_slurm()
needs_slurm = pytest.mark.skipif(bool(WHY), reason=WHY)


def _short_dir(prefix: str) -> Path:
    # short: munge's and supervisord's unix socket paths are limited to 107 bytes
    return Path(tempfile.mkdtemp(prefix=prefix, dir="/tmp"))


def _cluster(d: Path, *args: str, timeout: float = 120, env: dict | None = None):
    return subprocess.run(
        ["bash", str(CLUSTER), args[0], str(d), *args[1:]],
        capture_output=True, text=True, timeout=timeout, env=env,
    )  # fmt: skip


class Cluster:
    """A local Slurm cluster of ``nodes`` nodes in its own folder (``up`` once, ``down``)."""

    def __init__(self, nodes: int) -> None:
        self.dir = _short_dir("nsl")
        self.nodes = nodes
        env = {**os.environ, "SLURM_LOCAL_PORT": str(free_port())}
        t0 = time.monotonic()
        done = _cluster(self.dir, "up", str(nodes), env=env)
        self.up_s = round(time.monotonic() - t0, 2)
        if done.returncode:
            _cluster(self.dir, "down")
            shutil.rmtree(self.dir, ignore_errors=True)
            pytest.skip(f"the local Slurm cluster did not come up: {done.stderr.strip()[-600:]}")

    def run(self, *argv: str, env: dict | None = None, timeout: float = 60) -> str:
        done = _cluster(self.dir, "exec", *argv, env=env, timeout=timeout)
        assert done.returncode == 0, f"{argv}: {done.stdout}{done.stderr}"
        return done.stdout

    def job(self, job_id: str) -> dict[str, str]:
        """``scontrol show job``'s fields (JobState, Restarts, NodeList, ...)."""
        out = self.run("scontrol", "-o", "show", "job", job_id)
        return dict(re.findall(r"(\w+)=(\S*)", out))

    def wait_job(self, job_id: str, pred, timeout: float, what: str) -> dict[str, str]:
        deadline = time.monotonic() + timeout
        while True:
            info = self.job(job_id)
            if pred(info):
                return info
            assert time.monotonic() < deadline, f"job {job_id} not {what} after {timeout} s: {info}"
            time.sleep(0.5)  # slurmctld has no event to wait on from outside

    def close(self) -> None:
        _cluster(self.dir, "down")
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture(scope="module")
def inputs():
    """The tiny fleet's config and inputs (tokenizer, random tiny SFT checkpoint, a pool)."""
    import hashlib

    import torch

    from learner.grpo.pool import PoolEntry, save_pool
    from rl_service.policy import NavVLM, TorchPolicy, save_policy
    from rl_service.tokens.motion import synthetic_chunks
    from rl_service.tokens.rvq import RVQTokenizer
    from rl_service.tokens.vocab import Vocabulary

    d = _short_dir("nsa")
    data = yaml.safe_load(BASE.read_text())
    for section, values in FAST.items():
        data[section] = {**data.get(section, {}), **values}
    data["fleet"].update(
        sft_checkpoint=str(d / "sft.safetensors"),
        tokenizer=str(d / "rvq.safetensors"),
        pool=str(d / "pool.json"),
    )
    cfg_path = d / "fleet.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    cfg = load_config(cfg_path)
    tok = RVQTokenizer.fit(synthetic_chunks(1000), codebook_size=16, iters=2, refine_rounds=0)
    tok.save(d / "rvq.safetensors")
    torch.manual_seed(0)
    vocab = Vocabulary.from_config(cfg.tokens)
    policy = TorchPolicy(NavVLM.from_preset("tiny", vocab.size), vocab, cfg.history)
    save_policy(policy, d / "sft.safetensors", tok.codebook_hash)
    scenes = ["apartment-train-0000", "house-train-0000", "commercial-train-0000"]
    pool = [
        PoolEntry("objectnav", s, hashlib.sha256(s.encode()).hexdigest()[:16], seed, 1, 2)
        for s in scenes
        for seed in range(1, 5)
    ]
    save_pool(pool, d / "pool.json")
    yield cfg_path
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def one_node():
    c = Cluster(1)
    yield c
    c.close()


@pytest.fixture(scope="module", autouse=True)
def report():
    yield
    if MEASURED:
        out = Path(tempfile.gettempdir()) / "slurm_measurements.json"
        out.write_text(json.dumps(MEASURED, indent=1))
        print(f"\nSlurm measurements ({out}):\n{json.dumps(MEASURED, indent=1)}")


def _submit(c: Cluster, cfg: Path, work: Path, iterations: int, nodes: int = 1) -> str:
    """sbatch the script from ``work`` (its run folder: work/runs/slurm-<job id>)."""
    env = {
        **os.environ,
        "MUJOCO_GL": "egl",
        "NAVRL_PYTHON": PY,
        "NAVRL_CONFIG": str(cfg),
        "NAVRL_ITERATIONS": str(iterations),
        "NAVRL_WORKERS": "1",
        "NAVRL_PORT": str(free_port()) if nodes == 1 else "7447",  # a namespace's own port
        "NAVRL_LOCAL": str(work / "local"),
    }
    for name in ("NAVRL_FLEET_KEY", "NAVRL_RUN", "NAVRL_HEAD_ADDR", "NAVRL_DRY_RUN"):
        env.pop(name, None)
    out = c.run(
        "sbatch", "--parsable", f"--nodes={nodes}", "--cpus-per-task=2", "--time=00:20:00",
        f"--chdir={work}", f"--output={work}/job-%j.out", str(SCRIPT), env=env,
    )  # fmt: skip
    return out.strip().split(";")[0]


def _rows(run: Path) -> list[dict]:
    path = run / "metrics.jsonl"
    if not path.is_file():
        return []
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def _job_pids(job_id: str) -> list[str]:
    """Processes of the job left on this machine (SLURM_JOB_ID in their environment)."""
    left = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            env = (p / "environ").read_bytes().split(b"\0")
            cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if f"SLURM_JOB_ID={job_id}".encode() in env:
            left.append(f"{p.name} {cmd[:120]}")
    return left


def _wait_rows(run: Path, n: int, timeout: float, log: Path) -> list[dict]:
    deadline = time.monotonic() + timeout
    while len(rows := _rows(run)) < n:
        assert time.monotonic() < deadline, f"{len(rows)} of {n} iterations: {_tail(log)}"
        time.sleep(0.5)  # a file the learner appends to: nothing to wait on but the file
    return rows


def _tail(path: Path, n: int = 3000) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return f"({path} missing)"


def _logs(run: Path) -> str:
    return "\n".join(f"--- {p}\n{_tail(p, 1500)}" for p in sorted(run.glob("logs/**/*.log")))


@pytest.mark.slow
@needs_slurm
def test_one_node_trains_its_iterations(one_node, inputs):
    work = _short_dir("nsw")
    t0 = time.monotonic()
    job = _submit(one_node, inputs, work, iterations=3)
    info = one_node.wait_job(job, lambda j: j["JobState"] not in ("PENDING", "RUNNING",
                             "CONFIGURING", "COMPLETING"), 600, "finished")  # fmt: skip
    wall = round(time.monotonic() - t0, 1)
    run, out = work / "runs" / f"slurm-{job}" / "head", work / f"job-{job}.out"
    assert info["JobState"] == "COMPLETED", _tail(out) + _logs(run)
    rows = _rows(run)
    assert [r["iteration"] for r in rows] == [1, 2, 3], rows
    assert all(r["episodes"] == 2 * 2 for r in rows)
    said = out.read_text()
    assert "navrl fleet: node 0 = localhost (tcp/127.0.0.1:" in said and "1 nodes" in said
    assert "navrl down: Shut down" in said, said
    assert not _job_pids(job)
    MEASURED["one_node"] = {"nodes": 1, "iterations": 3, "job_s": wall,
                            "cluster_up_s": one_node.up_s, "job": job}  # fmt: skip
    shutil.rmtree(work, ignore_errors=True)


@pytest.mark.slow
@needs_slurm
def test_scancel_stops_every_program_cleanly(one_node, inputs):
    work = _short_dir("nsw")
    job = _submit(one_node, inputs, work, iterations=200)
    run, out = work / "runs" / f"slurm-{job}" / "head", work / f"job-{job}.out"
    _wait_rows(run, 1, 300, out)
    running = _job_pids(job)
    assert any("supervisord" in p for p in running), running
    t0 = time.monotonic()
    one_node.run("scancel", job)
    info = one_node.wait_job(job, lambda j: j["JobState"] == "CANCELLED", 120, "CANCELLED")
    deadline = time.monotonic() + 60  # CANCELLED comes with the signal; the steps end after
    while _job_pids(job) and time.monotonic() < deadline:
        time.sleep(0.2)
    stop_s = round(time.monotonic() - t0, 1)
    assert not _job_pids(job), _job_pids(job)
    said = out.read_text()
    assert "navrl down: Shut down" in said, said  # node 0's trap ran navrl down
    sup = (run / "logs" / "supervisord.log").read_text()
    stopped = re.findall(r"stopped: (\S+) \((.*?)\)", sup)
    names = {"n0-router", "n0-infer0", "n0-worker0", "n0-learner"}
    assert names <= {n for n, _ in stopped}, sup[-2000:]
    assert "SIGKILL" not in sup, sup[-2000:]  # each stopped on SIGINT within its stopwaitsecs
    rows = _rows(run)
    its = [r["iteration"] for r in rows]
    assert its == list(range(1, len(its) + 1)), its
    MEASURED["scancel"] = {
        "nodes": 1, "iterations_done": len(its), "stop_s": stop_s, "job": job,
        "state": info["JobState"], "programs_stopped": dict(stopped), "processes_left": 0,
    }  # fmt: skip
    shutil.rmtree(work, ignore_errors=True)


@pytest.mark.slow
@needs_slurm
def test_a_lost_node_requeues_the_job_and_the_learner_resumes(one_node, inputs):
    work = _short_dir("nsw")
    total = 6
    t0 = time.monotonic()
    job = _submit(one_node, inputs, work, iterations=total)
    run, out = work / "runs" / f"slurm-{job}" / "head", work / f"job-{job}.out"
    _wait_rows(run, 2, 300, out)
    killed = _cluster(one_node.dir, "kill-node", "localhost")
    assert killed.returncode == 0, killed.stderr
    t_kill = time.monotonic()
    saved = json.loads((run / "learner_state.json").read_text())["iteration"]
    rows_at_kill = len(_rows(run))
    assert not _job_pids(job)  # the node's processes are gone with it
    # slurmctld finds the node silent (SlurmdTimeout), marks it DOWN, requeues the job
    info = one_node.wait_job(job, lambda j: int(j.get("Restarts", 0)) >= 1, 120, "requeued")
    requeued_s = round(time.monotonic() - t_kill, 1)
    held = f"{info.get('Reason')} until {info.get('StartTime')}"  # a requeued job: +120 s
    node = one_node.run("sinfo", "-h", "-N", "-o", "%t %E").strip()
    started = _cluster(one_node.dir, "start-node", "localhost")
    assert started.returncode == 0, started.stderr
    t_back = time.monotonic()
    deadline = time.monotonic() + 60
    while one_node.run("sinfo", "-h", "-N", "-o", "%t").strip() != "idle":
        assert time.monotonic() < deadline, one_node.run("sinfo", "-N")
        time.sleep(0.5)  # the node back (ReturnToService=2), then the job may start
    one_node.run("scontrol", "update", f"JobId={job}", "StartTime=now")  # not 2 minutes on
    info = one_node.wait_job(
        job, lambda j: j["JobState"] not in ("PENDING", "RUNNING", "CONFIGURING", "COMPLETING",
                                             "REQUEUED"),
        600, "finished after its requeue",
    )  # fmt: skip
    wall = round(time.monotonic() - t0, 1)
    daemons = _tail(one_node.dir / "log" / "slurmctld.log", 1500)
    daemons += _tail(one_node.dir / "log" / "slurmd-localhost.log", 1500)
    assert info["JobState"] == "COMPLETED", _tail(out) + _logs(run) + daemons
    rows = _rows(run)
    its = [r["iteration"] for r in rows]
    assert its == list(range(1, total + 1)), its  # every iteration once
    first = {r["iteration"]: r["epoch"] for r in rows}
    assert len({first[i] for i in range(1, saved + 1)}) == 1
    assert all(first[i] > first[1] for i in range(saved + 1, total + 1)), rows
    said = out.read_text()
    assert "(start 2 of job" in said, said
    learner = next(run.glob("logs/*/n0-learner.log")).read_text()
    assert f"from iteration {saved} " in learner, learner[-2000:]
    assert not _job_pids(job)
    MEASURED["requeue"] = {
        "nodes": 1, "iterations": total, "job": job, "job_s": wall,
        "rows_at_kill": rows_at_kill, "saved_iteration": saved,
        "kill_to_requeue_s": requeued_s, "node_after_kill": node, "held_until": held,
        "back_to_done_s": round(time.monotonic() - t_back, 1), "restarts": info.get("Restarts"),
        "epochs": sorted(set(first.values())),
    }  # fmt: skip
    shutil.rmtree(work, ignore_errors=True)


@pytest.fixture(scope="module")
def two_nodes():
    from tests.netns import netns_unavailable

    why = netns_unavailable()
    if why:
        pytest.skip(f"no network namespaces here: {why}")
    c = Cluster(2)
    yield c
    c.close()


@pytest.mark.slow
@needs_slurm
def test_two_nodes_in_namespaces_train_their_iterations(two_nodes, inputs):
    work = _short_dir("nsw")
    t0 = time.monotonic()
    job = _submit(two_nodes, inputs, work, iterations=3, nodes=2)
    info = two_nodes.wait_job(job, lambda j: j["JobState"] not in ("PENDING", "RUNNING",
                              "CONFIGURING", "COMPLETING"), 600, "finished")  # fmt: skip
    wall = round(time.monotonic() - t0, 1)
    run, out = work / "runs" / f"slurm-{job}" / "head", work / f"job-{job}.out"
    assert info["JobState"] == "COMPLETED", _tail(out) + _logs(run) + _logs(work / "local" / "n1")
    rows = _rows(run)
    assert [r["iteration"] for r in rows] == [1, 2, 3], rows
    said = out.read_text()
    assert "node 0 = n0 (tcp/10.77.1.1:7447), 2 nodes" in said, said
    w = next((work / "local" / "n1").glob("logs/*/n1-worker0.log")).read_text()
    assert "navrl sim-worker n1-worker0: started (" in w
    assert not _job_pids(job)
    MEASURED["two_nodes"] = {"nodes": 2, "iterations": 3, "job_s": wall, "job": job,
                             "cluster_up_s": two_nodes.up_s}  # fmt: skip
    shutil.rmtree(work, ignore_errors=True)


def test_a_one_node_job_runs_the_workers_on_node_0(tmp_path):
    """Not slow, no Slurm: the dry run of one node (the stand-in srun of tests/slurm_dry_run.py)."""
    from tests.slurm_dry_run import dry_run, up_config

    nodes = dry_run(tmp_path, 1)
    assert sorted(nodes) == ["n0"]
    cfg, iterations = up_config(nodes["n0"])
    assert cfg.fleet.roles == ("router", "infer", "workers", "learner") and iterations == 7
    assert cfg.fleet.num_sim_workers == 4  # one per 2 CPUs of the task
