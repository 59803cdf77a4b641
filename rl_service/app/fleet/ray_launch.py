"""``navrl up --launcher ray``: the fleet's role programs as actors on a Ray cluster.

Ray only places and supervises; zenoh still carries every message. ``up`` does what the
supervisord launcher does before it starts anything (:func:`rl_service.app.fleet.preflight.
check_inputs`, :func:`rl_service.app.fleet.keys.resolve_run_id`, the fleet key, the resolved
config, :func:`rl_service.app.fleet.programs.fleet_programs`), then joins the cluster
(``fleet.ray.address``) and creates one detached actor per run, ``navrl-fleet-<run id>`` in
namespace ``fleet.ray.namespace``: the supervisor. It places each program in an actor of
its own (:class:`ProgramProcess`) with the role's resources (:func:`role_resources`), which
runs the program's argv as a subprocess, its output appended to
``<run_dir>/logs/<run_id>/<program>.log``, and it restarts programs by supervisord's rules
(:mod:`rl_service.app.fleet.supervise`: ``fleet.startsecs``, ``fleet.startretries``,
autorestart; FATAL after ``startretries + 1`` failed starts in a row). A restarted program
gets a new actor, so Ray may place it on another node with the resources; one whose actor
died (its node, or ``ray.kill``) is restarted like one that crashed. ``up`` writes
``<run_dir>/ray_fleet.json`` (cluster address, namespace, actor name), by which ``navrl down``
and ``navrl status`` from any process of the cluster find the supervisor.

The key: ``up`` writes it to ``<run_dir>/supervised.key`` (mode 0600) as the supervisord
launcher does, and each program runs through :func:`rl_service.app.fleet.keys.exec_with_key`
(``python -m rl_service.app.fleet.launch ENV_NAME KEY_FILE -- COMMAND...``), which reads the
file into the environment variable and execs the program. Only the file's path crosses Ray
(actor arguments, the object store) or a command line; the run folder must therefore be the
same path on every node (shared storage), as the checkpoint, tokenizer and pool paths
already must. Each program's subprocess gets ``PR_SET_PDEATHSIG`` (SIGKILL), so no program
outlives its actor.

Offers:
    up, down, fleet_report, role_resources, supervisor_name, FLEET_FILE, ProgramProcess,
    FleetSupervisor, RayRunner.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

try:
    import ray
except ImportError as exc:  # the optional extra
    raise ImportError(
        'the Ray launcher (fleet.launcher: ray) needs Ray: pip install -e ".[ray]"'
    ) from exc

from rl_service.app.fleet.keys import (
    KEY_FILE,
    RUN_ID_FILE,
    check_fleet_key,
    fleet_key,
    log_dir,
    resolve_run_id,
    write_private,
)
from rl_service.app.fleet.launch import RESOLVED, START_MARK
from rl_service.app.fleet.programs import Program, fleet_programs
from rl_service.app.fleet.supervise import Supervision
from rl_service.app.fleet.supervisord import FleetError, _last_lines, _said
from rl_service.config import NavrlConfig, dump_config

__all__ = [
    "FLEET_FILE",
    "FleetSupervisor",
    "ProgramProcess",
    "RayRunner",
    "down",
    "fleet_report",
    "role_resources",
    "supervisor_name",
    "up",
]

FLEET_FILE = "ray_fleet.json"  # in the run folder: where the run's supervisor actor is
GPU_ROLES = ("infer", "learner")  # the roles that load the policy on a device
SPAWN_TIMEOUT_S = 120.0  # s: for an actor to be placed and start its program
POLL_S = 0.5  # s: between the supervisor's polls of its programs
_PR_SET_PDEATHSIG = 1


def role_resources(cfg: NavrlConfig, role: str) -> dict[str, float]:
    """The Ray resources of one program of ``role``: ``fleet.ray.<role>``, else the default.

    The default is 1 CPU, and 1 GPU more for the inference servers and the learner when
    the config asks for a device (``policy.backend: hf`` with ``policy.hf.device`` cuda or
    cuda:N; ``auto`` asks for none).
    """
    given = getattr(cfg.fleet.ray, role)
    if given:
        out: dict[str, float] = {}
        for entry in given:
            name, amount = entry.split("=", 1)
            out[name] = out.get(name, 0.0) + float(amount)
        return out
    out = {"CPU": 1.0}
    p = cfg.policy
    if role in GPU_ROLES and p.backend == "hf" and p.hf.device.startswith("cuda"):
        out["GPU"] = 1.0
    return out


def supervisor_name(run_id: str) -> str:
    """The Ray actor name of a run's supervisor: ``navrl-fleet-<run id>``."""
    return f"navrl-fleet-{run_id}"


def _child_setup() -> None:  # pragma: no cover - runs in the forked child
    """In the child before exec: SIGKILL when the actor's process (its parent) dies.

    Also SIGINT and SIGTERM back to their defaults and no signal blocked: a Ray worker
    ignores SIGINT, and an ignored or blocked signal stays so across exec (Python then
    installs no KeyboardInterrupt handler, and ``navrl down``'s SIGINT would go unheard).
    """
    import ctypes

    signal.pthread_sigmask(signal.SIG_SETMASK, [])
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


@ray.remote(max_restarts=0)
class ProgramProcess:
    """One start of one program: its argv as a subprocess of this actor, logged to a file."""

    def __init__(self) -> None:
        self.proc: subprocess.Popen | None = None

    def start(
        self, argv: Sequence[str], key_env: str, key_file: str, log: str, cwd: str
    ) -> tuple[str, int]:
        """Run ``argv`` with the key of ``key_file`` in ``$key_env``; returns (node, pid)."""
        shim = [sys.executable, "-m", "rl_service.app.fleet.launch", key_env, key_file, "--"]
        env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
        with open(log, "ab") as out:  # the child holds its own descriptor
            self.proc = subprocess.Popen(
                [*shim, *argv],
                cwd=cwd,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                preexec_fn=_child_setup,
            )
        return _node(), self.proc.pid

    def poll(self) -> int | None:
        """The program's exit status, None while it runs."""
        return None if self.proc is None else self.proc.poll()

    def stop(self, timeout_s: float) -> int | None:
        """SIGINT (the programs' clean stop), SIGKILL after ``timeout_s``; the exit status."""
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


def _node() -> str:
    """``<ip>/<node id prefix>`` of the node this code runs on."""
    node_id = ray.get_runtime_context().get_node_id()
    return f"{ray.util.get_node_ip_address()}/{node_id[:8]}"


class RayRunner:
    """The :class:`rl_service.app.fleet.supervise.Runner` of the supervisor: actor per start."""

    def __init__(
        self, resources: dict[str, dict[str, float]], key_env: str, key_file: str, logs: str,
        cwd: str, prefix: str,
    ) -> None:  # fmt: skip
        self.resources, self.key_env, self.key_file = resources, key_env, key_file
        self.logs, self.cwd, self.prefix, self.starts = logs, cwd, prefix, 0

    def spawn(self, program: Program) -> tuple[Any, str, int, str]:
        """A new actor with the role's resources, running ``program``."""
        res, self.starts = dict(self.resources[program.role]), self.starts + 1
        name = f"{self.prefix}.{program.name}.{self.starts}"  # each start its own actor
        actor = ProgramProcess.options(
            name=name, num_cpus=res.pop("CPU", 0.0), num_gpus=res.pop("GPU", 0.0), resources=res
        ).remote()
        log = str(Path(self.logs) / f"{program.name}.log")
        try:
            node, pid = ray.get(
                actor.start.remote(program.argv, self.key_env, self.key_file, log, self.cwd),
                timeout=SPAWN_TIMEOUT_S,
            )
        except Exception:
            ray.kill(actor)
            raise
        return actor, node, pid, name

    def poll(self, handle: tuple[Any, str, int, str]) -> tuple[bool, int | None]:
        """(exited, status); a dead actor is a lost program (status None)."""
        try:
            status = ray.get(handle[0].poll.remote(), timeout=30)
        except ray.exceptions.GetTimeoutError:
            return False, None  # a busy node: asked again at the next tick
        except ray.exceptions.RayError:
            return True, None
        if status is None:
            return False, None
        ray.kill(handle[0])  # this start is over; a restart gets a new actor
        return True, status

    def where(self, handle: tuple[Any, str, int, str]) -> tuple[str, int | None, str]:
        """(node, pid, actor name) of a start."""
        return handle[1], handle[2], handle[3]

    def stop(
        self, handles: Sequence[tuple[Any, str, int, str]], timeout_s: float
    ) -> list[int | None]:
        """SIGINT every program of ``handles`` at once, wait, end their actors; exit statuses."""
        refs = [h[0].stop.remote(timeout_s) for h in handles]
        statuses: list[int | None] = []
        for ref in refs:
            try:
                statuses.append(ray.get(ref, timeout=timeout_s + 30))
            except ray.exceptions.RayError:
                statuses.append(None)  # its actor died: so did its program (PR_SET_PDEATHSIG)
        for h in handles:
            ray.kill(h[0])
        return statuses


@ray.remote(num_cpus=0, max_restarts=0, max_concurrency=4)
class FleetSupervisor:
    """A run's supervisor: starts its programs and keeps them running (supervisord's rules)."""

    def __init__(
        self, programs: list[Program], runner: RayRunner, startsecs: int, startretries: int,
        run_id: str,
    ) -> None:  # fmt: skip
        self.sup = Supervision(programs, runner, startsecs, startretries)
        self.run_id, self.lock, self.stopped = run_id, threading.Lock(), threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        with self.lock:
            self.sup.start()
        while not self.stopped.wait(POLL_S):
            with self.lock:
                try:
                    self.sup.tick()
                except Exception:  # a Ray hiccup must not end the supervision: next tick
                    traceback.print_exc()  # to the actor's log in Ray's session folder

    def status(self) -> dict:
        """The run id and one row per program (state, node, pid, restarts, ...)."""
        return {"run_id": self.run_id, "node": _node(), "programs": self.sup.rows()}

    def stop(self, timeout_s: float) -> list[dict]:
        """Stop every program (reverse priority, SIGINT then SIGKILL); the final rows."""
        self.stopped.set()
        self.sup.stopping = True  # a tick under way starts nothing more
        with self.lock:
            self.sup.stop(timeout_s)
        return self.sup.rows()


def _connect(address: str, namespace: str) -> None:
    """Join the Ray cluster at ``address`` ('' = $RAY_ADDRESS, else this host's)."""
    if ray.is_initialized():
        return
    address = address or os.environ.get("RAY_ADDRESS") or "auto"
    try:
        ray.init(
            address=address, namespace=namespace, log_to_driver=False,
            logging_level=logging.WARNING, configure_logging=False,
        )  # fmt: skip
    except ConnectionError as exc:
        raise FleetError(
            f"fleet.ray.address {address!r}: no Ray cluster to join ({exc}); start one "
            "(`ray start --head`) or set fleet.ray.address / $RAY_ADDRESS"
        ) from None


def _fleet_file(run: Path) -> dict | None:
    """The run folder's ``ray_fleet.json`` (None when no Ray fleet was started there)."""
    path = run / FLEET_FILE
    return json.loads(path.read_text()) if path.is_file() else None


def _supervisor(where: dict) -> Any:
    """The run's supervisor actor, or None when it is gone."""
    try:
        return ray.get_actor(where["actor"], namespace=where["namespace"])
    except ValueError:
        return None


def up(
    cfg: NavrlConfig, config_path: str | Path, iterations: int | None = None, wait: bool = True
) -> Path:
    """Check the inputs, write the run's files, start the fleet on the Ray cluster.

    With ``wait``, returns once every program runs and has written its start line (at most
    ``fleet.ready_timeout_s``). Returns the path of ``<run_dir>/ray_fleet.json``.

    Raises:
        ValueError: An input check failed, or the run id or fleet key cannot be used;
            nothing is started.
        FleetError: No cluster to join, a fleet of the folder still runs, or a program went
            FATAL (the fleet is stopped again; the error holds its log's last lines).
    """
    from rl_service.app.fleet.preflight import check_inputs

    f = cfg.fleet
    check_inputs(cfg)
    run_id = resolve_run_id(cfg)
    cfg = replace(cfg, transport=replace(cfg.transport, run_id=run_id))
    run = Path(f.run_dir).resolve()
    env_name = cfg.transport.shared_key_env
    key = fleet_key(run, env_name, generate="learner" in f.roles)
    data = check_fleet_key(key, env_name)
    _connect(f.ray.address, f.ray.namespace)
    old = _fleet_file(run)
    if old and _supervisor(old) is not None:
        raise FleetError(
            f"fleet.run_dir {f.run_dir}: a Ray fleet is already running there (actor "
            f"{old['actor']}); stop it first with `navrl down {f.run_dir}`"
        )
    resolved = run / RESOLVED
    programs = fleet_programs(cfg, resolved, iterations)
    logs = log_dir(run, run_id)
    run.mkdir(parents=True, exist_ok=True)
    (run / RUN_ID_FILE).write_text(run_id + "\n")
    resolved.write_text(
        f"# written by `navrl up --launcher ray {config_path}`: the config every program of "
        f"run {run_id} loads\n" + dump_config(cfg)
    )
    logs.mkdir(parents=True, exist_ok=True)
    write_private(run / KEY_FILE, data)
    stamp = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    for p in programs:  # as the supervisord launcher: the marker _last_lines reads after
        with (logs / f"{p.name}.log").open("a") as log:
            log.write(f"--- navrl up {stamp}: run {run_id}, program {p.name} (ray) ---\n")
    resources = {p.role: role_resources(cfg, p.role) for p in programs}
    name = supervisor_name(run_id)
    runner = RayRunner(resources, env_name, str(run / KEY_FILE), str(logs), os.getcwd(), name)
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=True)
    sup = FleetSupervisor.options(
        name=name, namespace=f.ray.namespace, lifetime="detached", scheduling_strategy=here
    ).remote(programs, runner, f.startsecs, f.startretries, run_id)
    where = {
        "address": ray.get_runtime_context().gcs_address,
        "namespace": f.ray.namespace,
        "actor": name,
        "run_id": run_id,
        "stop_timeout_s": f.ray.stop_timeout_s,
    }
    (run / FLEET_FILE).write_text(json.dumps(where, indent=1) + "\n")
    if wait:
        try:
            _wait_started(sup, programs, logs, f.startretries, f.ready_timeout_s)
        except FleetError:
            down(run)
            raise
    return run / FLEET_FILE


def _wait_started(
    sup: Any, programs: Sequence[Program], logs: Path, startretries: int, timeout_s: float
) -> None:
    """Return once every program runs (or exited 0) and its log has its start line."""
    deadline = time.monotonic() + timeout_s
    pending = [p.name for p in programs]
    rows: dict[str, dict] = {}
    while time.monotonic() < deadline:
        rows = {r["name"]: r for r in ray.get(sup.status.remote(), timeout=60)["programs"]}
        pending = []
        for p in programs:
            r, log = rows[p.name], logs / f"{p.name}.log"
            said = _said(log, START_MARK[p.role])
            if r["state"] == "FATAL" or (not said and r["restarts"] > startretries):
                tail = "\n".join("    " + x for x in _last_lines(log)) or "    (its log is empty)"
                raise FleetError(f"{p.name} went {r['state']}: {r['said']}; the last lines "
                                 f"of {log}:\n{tail}")  # fmt: skip
            ok = r["state"] == "RUNNING" or (r["state"] == "EXITED" and r["exit_status"] == 0)
            if not (said and (ok or r["state"] == "STARTING")):
                pending.append(p.name)
        if not pending:
            return
        time.sleep(POLL_S)
    late = ", ".join(f"{n} {rows.get(n, {}).get('state', 'UNKNOWN')}" for n in pending)
    raise FleetError(
        f"programs not started after {timeout_s:g} s: {late} (see their logs in {logs}; on a "
        "loaded cluster raise fleet.ready_timeout_s)"
    )


def down(run_dir: str | Path, timeout_s: float | None = None) -> list[dict]:
    """Stop the Ray fleet of a run folder: every program, then its supervisor actor.

    Returns the programs' last rows. ``timeout_s`` (default ``fleet.ray.stop_timeout_s`` of
    its ``up``) is how long each program has after SIGINT before it is killed.

    Raises:
        FileNotFoundError: No Ray fleet was started in ``run_dir``.
        FleetError: No cluster to join.
    """
    run = Path(run_dir).resolve()
    where = _fleet_file(run)
    if where is None:
        raise FileNotFoundError(f"no {FLEET_FILE} in {run_dir}: was a Ray fleet started there?")
    _connect(where["address"], where["namespace"])
    sup = _supervisor(where)
    rows: list[dict] = []
    if sup is not None:
        wait = where.get("stop_timeout_s", 30.0) if timeout_s is None else timeout_s
        rows = ray.get(sup.stop.remote(wait), timeout=wait * 5 + 60)
        ray.kill(sup)
    (run / FLEET_FILE).unlink()
    return rows


def fleet_report(run_dir: str | Path) -> str:
    """The Ray fleet of a run folder: each program's state, node, pid, restarts; "" if none.

    A program that is FATAL, in BACKOFF, or restarted is followed by its log's last lines.
    """
    run = Path(run_dir).resolve()
    where = _fleet_file(run)
    if where is None:
        return ""
    _connect(where["address"], where["namespace"])
    sup = _supervisor(where)
    head = (
        f"Ray fleet of {run} (run {where['run_id']}, actor {where['namespace']}/{where['actor']})"
    )
    if sup is None:
        return f"{head}: its supervisor actor is gone (the cluster was restarted?)"
    st = ray.get(sup.status.remote(), timeout=60)
    rows = [("program", "node", "state", "restarts", "pid", "supervisor says")]
    rows += [
        (r["name"], r["node"] or "-", r["state"], str(r["restarts"]), str(r["pid"] or "-"),
         r["said"])
        for r in st["programs"]
    ]  # fmt: skip
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = [f"{head}, supervisor on {st['node']}:"]
    for r in rows:
        lines.append(
            "  " + "  ".join(f"{c:<{w}}" for c, w in zip(r, widths, strict=False)) + "  " + r[5]
        )
    logs = log_dir(run, where["run_id"])
    for r in st["programs"]:
        if r["state"] in ("FATAL", "BACKOFF") or r["restarts"]:
            log = logs / f"{r['name']}.log"
            lines.append(f"{r['name']} is {r['state']} after {r['restarts']} restarts; the last "
                         f"lines of {log}:")  # fmt: skip
            lines += ["    " + x for x in _last_lines(log)]
    return "\n".join(x.rstrip() for x in lines)
