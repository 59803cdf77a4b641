"""kill -9 in a fleet under the real supervisord: a simulator worker mid-job, then the
inference server and the router mid-iteration.

The fleet is ``navrl up`` of a tiny config with the fault suite's short timeouts (router,
one inference server, two workers, the learner for four iterations, each under supervisord
with autorestart). The test's own session opens the jobs and results as they are sent: the
first job whose results are not all back gets its worker killed (SIGKILL, the job half
run), a running job of a later iteration gets the inference server killed, and one of a
later iteration still the router (every zenoh session loses its links and reconnects to the
restarted router); supervisord restarts each. The run must end as if nothing happened:
every program running again (the learner exited 0), every iteration written once with every
group complete, no job dropped and no seed quarantined (the losses are the worker's and the
infrastructure's, never the seed's), and the restarted server (started from the SFT
checkpoint) serving the run's own (run, epoch, version). The learner's kill at each
checkpoint write is ``tests/test_runstate.py``.
"""

import collections
import json
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from rl_service.config import load_config
from rl_service.net.envelope import FleetAuth
from rl_service.net.messages import RolloutJob, RolloutResult, StatusRecord, decode
from rl_service.net.transport import free_port, open_session, subscribe
from tests.fleet import FAULT_SETS as SETS
from tests.fleet import KEY

EXTRA = [  # episodes long enough to be killed in; an outage is infrastructure for long
    "sim.max_steps=20",
    "rewards.vln.t0=20",
    "learner.max_infra_retries=1000",
]
ITERATIONS = 4  # the worker dies in iteration 1 or 2, the server and the router later
RUN_ID = "kill-suite"  # every program of the up seals under it


def _config(sets: list[str]) -> dict:
    """The nested YAML of dotted ``key=value`` settings (values parsed as YAML scalars)."""
    out: dict = {}
    for s in sets:
        key, value = s.split("=", 1)
        *path, last = key.split(".")
        node = out
        for k in path:
            node = node.setdefault(k, {})
        node[last] = yaml.safe_load(value)
    return out


class Supervised:
    """A fleet started by ``navrl up``; programs by supervisord name (router, infer0, ...)."""

    def __init__(self, assets: Path, tmp: Path) -> None:
        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.run = tmp / "run"
        data = _config([*SETS, *EXTRA, f"transport.run_id={RUN_ID}"])
        data["fleet"] = {
            "num_sim_workers": 2,
            "num_infer_servers": 1,
            "run_dir": str(self.run),
            "router": self.ep,
            "sft_checkpoint": str(assets / "sft.safetensors"),
            "tokenizer": str(assets / "rvq.safetensors"),
            "pool": str(assets / "pool.json"),
            "startsecs": 2,  # RUNNING (and restarted RUNNING) after 2 s up
        }
        self.config = tmp / "fleet.yaml"
        self.config.write_text(yaml.safe_dump(data))
        cfg = load_config(self.config)
        self.auth = FleetAuth(KEY.encode(), RUN_ID, "status/watch")
        self.jobs: queue.Queue = queue.Queue()  # jobs as sent (Opened, keyed by worker)
        self.results: queue.Queue = queue.Queue()
        self.done: collections.Counter = collections.Counter()  # job id -> results back
        self.status: queue.Queue = queue.Queue()
        self.latest: dict[str, dict] = {}
        opened: list = []

        def watch() -> None:  # a client waits for the router that `up` is about to start
            opened.append(open_session(cfg.transport, mode="client", connect=[self.ep], listen=[]))
            subscribe(opened[0], "navrl/jobs/*", self.auth, self.jobs.put)
            subscribe(opened[0], "navrl/results", self.auth, self.results.put)
            subscribe(opened[0], "navrl/status/**", self.auth, self.status.put)

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        up = subprocess.run(
            [sys.executable, "-m", "rl_service.app.cli", "up", str(self.config), "--iterations",
             str(ITERATIONS)],
            env={**os.environ, "NAVRL_FLEET_KEY": KEY}, capture_output=True, text=True,
            timeout=120,
        )  # fmt: skip
        watcher.join(timeout=60)
        self.session = opened[0] if opened else None
        if up.returncode or self.session is None:
            self.down()  # whatever did start
            raise AssertionError(f"navrl up: {up.returncode}, {up.stderr}; watch {self.session}")

    def ctl(self, *args: str) -> str:
        conf = str(self.run / "supervisord.conf")
        cmd = [sys.executable, "-m", "supervisor.supervisorctl", "-c", conf, *args]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=30).stdout.strip()

    def pid(self, program: str) -> int:
        """The running pid of ``program`` (0 while it is not running)."""
        out = self.ctl("pid", program)
        return int(out) if out.isdigit() else 0

    def next_job(self, iteration: int, timeout: float) -> tuple[str, RolloutJob]:
        """The next job sent for ``iteration`` or a later one that is still running: (worker
        id, job), the job's results not all back yet.

        A job's iteration counts from 0 (metrics.jsonl's from 1).
        """
        deadline, seen = time.monotonic() + timeout, []
        while time.monotonic() < deadline:
            try:
                opened = self.jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            job = decode(opened.body, RolloutJob)
            while not self.results.empty():
                self.done[decode(self.results.get().body, RolloutResult).job_id] += 1
            seen.append((job.job_id, self.done[job.job_id]))
            if job.iteration >= iteration and self.done[job.job_id] < len(job.group_indices):
                return opened.key_expr.rsplit("/", 1)[1], job
        raise TimeoutError(f"no running job of iteration >= {iteration} in {timeout} s: {seen}")

    def wait_status(self, pred, timeout: float) -> tuple[dict, int]:
        """The first status record for which ``pred(process id, metrics, boot)`` holds.

        Returns its metrics and the sender's boot id (new at each start of the process).
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                opened = self.status.get(timeout=0.2)
            except queue.Empty:
                continue
            rec = decode(opened.body, StatusRecord)
            self.latest[rec.process_id] = rec.metrics
            if pred(rec.process_id, rec.metrics, opened.boot):
                return rec.metrics, opened.boot
        raise TimeoutError(f"no matching status record; latest: {self.latest}")

    def wait_running(self, program: str, old_pid: int, timeout: float) -> int:
        """supervisord's new pid of ``program`` after ``old_pid`` died."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            pid = self.pid(program)
            if pid and pid != old_pid and "RUNNING" in self.ctl("status", program):
                return pid
            time.sleep(0.5)
        raise TimeoutError(f"supervisord did not restart {program}: {self.ctl('status')}")

    def log(self, name: str) -> str:
        return (self.run / "logs" / RUN_ID / f"{name}.log").read_text()[-3000:]

    def down(self) -> None:
        if self.session is not None:
            self.session.close()
        subprocess.run([sys.executable, "-m", "rl_service.app.cli", "down", str(self.run)],
                       capture_output=True, timeout=90)  # fmt: skip


def _kill(pids: dict[str, int], fleet: Supervised, program: str) -> None:
    """kill -9 of ``program``'s running process; its pid goes into ``pids``."""
    pids[program] = fleet.pid(program)
    assert pids[program], fleet.ctl("status")
    os.kill(pids[program], 9)


@pytest.mark.slow  # four iterations and three restarts: 54 to 146 s measured here
def test_kill_9_of_a_worker_mid_job_the_server_and_the_router_mid_iteration(assets, tmp_path):
    fleet = Supervised(assets, tmp_path)
    killed: list[str] = []
    try:
        pids: dict[str, int] = {}  # each victim's pid, looked up as it is killed
        worker, job = fleet.next_job(0, 120)  # its episodes are being stepped right now
        assert job.iteration < ITERATIONS - 2, job.iteration
        _kill(pids, fleet, worker)
        killed.append(f"{worker} mid-job {job.job_id}")
        new_pids = {worker: fleet.wait_running(worker, pids[worker], 60)}

        _, server_boot = fleet.wait_status(lambda p, m, b: p == "infer0", 60)
        _, later = fleet.next_job(job.iteration + 1, 120)  # the next iteration's rollouts begin
        _kill(pids, fleet, "infer0")
        killed.append(f"infer0 mid-iteration {later.iteration + 1}")
        new_pids["infer0"] = fleet.wait_running("infer0", pids["infer0"], 60)
        # the restarted server (a new boot) serves the rest of that iteration's rollouts
        fleet.wait_status(
            lambda p, m, b: p == "infer0" and b != server_boot and m["decisions"], 120
        )

        _, last = fleet.next_job(later.iteration + 1, 120)
        assert last.iteration < ITERATIONS, last.iteration
        _kill(pids, fleet, "router")  # every session loses its links; zenoh clients reconnect
        killed.append(f"router mid-iteration {last.iteration + 1}")
        new_pids["router"] = fleet.wait_running("router", pids["router"], 60)

        deadline = time.monotonic() + 300
        while "EXITED" not in fleet.ctl("status", "learner") and time.monotonic() < deadline:
            assert "FATAL" not in fleet.ctl("status", "learner"), fleet.log("learner")
            time.sleep(1)
        assert "EXITED" in fleet.ctl("status", "learner"), fleet.log("learner")

        rows = [json.loads(x) for x in (fleet.run / "metrics.jsonl").read_text().splitlines()]
        assert [r["iteration"] for r in rows] == list(range(1, ITERATIONS + 1)), rows
        assert all(r["episodes"] == 4 and r["dropped_jobs"] == 0 for r in rows), rows
        hit = rows[job.iteration]
        assert hit["redispatches"] >= 1, hit  # the killed worker's job ran elsewhere
        state = json.loads((fleet.run / "learner_state.json").read_text())
        assert state["quarantined"] == [], state["quarantined"]
        epoch = json.loads((fleet.run / "epoch.json").read_text())
        want = (epoch["run_id"], epoch["epoch"], state["policy_version"])
        fleet.wait_status(
            lambda p, m, b: (
                p == "infer0" and (m["run_id"], m["epoch"], m["policy_version"]) == want
            ),
            60,
        )  # the restarted server (from the SFT checkpoint) serves the run's own weights
        assert {p: fleet.pid(p) for p in new_pids} == new_pids  # restarted once, running since
        for program in ("router", "infer0", "worker0", "worker1"):
            assert "RUNNING" in fleet.ctl("status", program), fleet.ctl("status")
        sup = (fleet.run / "logs" / "supervisord.log").read_text()
        for program in new_pids:
            assert f"exited: {program} (terminated by SIGKILL; not expected)" in sup, sup[-2000:]
        assert "exited: learner (exit status 0; expected)" in sup, sup[-2000:]
        assert sup.count("spawned: 'learner'") == 1, sup[-2000:]  # it never crashed
        print(
            f"\nkill suite: {len(killed)} kill -9 tried ({', '.join(killed)}), {len(killed)} "
            f"survived, 0 lost; redispatches {[r['redispatches'] for r in rows]}, infra failures "
            f"{[r['infra_failures'] for r in rows]}, infra waits "
            f"{[r['infra_waits'] for r in rows]}, job failures {[r['job_failures'] for r in rows]}"
        )
    finally:
        fleet.down()
