"""``navrl up`` / ``navrl down``: a fleet under supervisord, rendered from the config.

``up`` checks its inputs (:mod:`rl_service.app.fleet.preflight`: files of the right kind for the
roles of this host, codebook hashes, the router's port, no fleet already running there),
then writes ``<run_dir>/supervisord.conf`` from ``deploy/supervisor/*.tmpl`` with the
programs of ``fleet.roles``: the router (``--connect`` to each of ``fleet.router_connect``,
other hosts' routers), ``fleet.num_infer_servers`` inference servers,
``fleet.num_sim_workers`` simulator workers and the learner, each connected to
``fleet.router`` (this host's router), all with autorestart (a restarted learner resumes
from its checkpoint state) and SIGINT as stop signal. With ``fleet.host`` set, program names
and process ids are ``<host>-router``, ``<host>-worker0``, ... so ids are unique across
hosts. ``up`` starts supervisord and waits until every program is RUNNING and has written
its start line (:mod:`rl_service.runtime.startlog`; at most ``fleet.ready_timeout_s``); a program
that exits within ``fleet.startsecs`` ``fleet.startretries`` + 1 times in a row is FATAL, and
``up`` then stops the fleet and fails with the last lines of that program's log.
``down`` shuts supervisord down (each process stops cleanly on SIGINT).

The run id: every program of a run gets the same ``transport.run_id`` (bound into every
message MAC), the config's when set, else the id of the run the folder holds (a resumed
learner run keeps it), else a new random one; ``up`` writes it to ``<run_dir>/run_id`` and
the resolved config every program loads to ``<run_dir>/fleet_resolved.yaml``. A host
without the learner must be given the learner's host's run id (``--set
transport.run_id=$(cat <run_dir>/run_id)`` of that host) and its fleet key. Logs are per
run: ``<run_dir>/logs/<run_id>/<program>.log`` (``logs/supervisord.log`` is the supervisor's
own, of every ``up`` in the folder).

The fleet's HMAC key is taken from ``$NAVRL_FLEET_KEY`` or ``<run_dir>/fleet.key``, which a
host that runs the learner generates (mode 0600). The key never enters supervisord.conf:
supervisord's ``environment=`` strips quote characters at the ends of values, cuts them at
``;`` / ``#`` comments and expands ``%``, so no quoting carries every key. ``up`` writes it
byte for byte into ``<run_dir>/supervised.key`` (mode 0600), and each program's command runs
through ``python -m rl_service.app.fleet.launch ENV_NAME KEY_FILE -- COMMAND...``
(:func:`exec_with_key`), which puts the file's bytes into the environment variable and
execs the program, so the key arrives unchanged whatever its bytes. A key that no
environment variable can carry (a NUL byte), that is not UTF-8 (the programs encode it so)
or that is empty is an error at ``up``. Paths and commands written into the config have
``%`` escaped (the run folder, part of log paths that supervisord expands twice, must have
none) and are refused when supervisord would misread them (a newline, or a ``;`` / ``#``
after whitespace).

``fleet.startsecs`` (default 10 s) must outlast a program's start-up, so that a crash in it is
a failed start. Measured with the tiny fleet's five programs started at once by ``navrl up``,
each one's CPU time read from ``/proc`` when its start line appears: 1.5 CPU-s for an
inference server, 1.6 for a worker, 2.5 for the learner (imports of torch and MuJoCo,
checkpoint loads, the session); about 8 CPU-s in all, so ~4-5 s of wall time on an idle
2-core host, and 10 s leaves twice that. On a loaded host the same start-ups take longer
(9-37 s from spawn at a load average of 11-13 on this 2-core machine): raise
``fleet.startsecs`` there. Clients wait for the router at most half of it
(``--router-wait``), so a missing router is a failed start (retried, then FATAL), not a
restart loop.

Offers:
    render_supervisord, render_programs, fleet_programs, check_fleet_key, exec_with_key,
    start_programs, wait_running, program_states, fleet_report, fleet_transport,
    resolve_run_id, log_dir, up, down, run_learner (up, wait for the learner to finish,
    down), learner_state, FleetError, Program.
"""

from __future__ import annotations

import os
import re
import secrets
import shlex
import subprocess
import sys
import time
import uuid
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from string import Template
from typing import NamedTuple, NoReturn

from rl_service.config import STARTSECS as DEFAULT_STARTSECS
from rl_service.config import NavrlConfig, dump_config

__all__ = [
    "FleetError",
    "Program",
    "check_fleet_key",
    "down",
    "exec_with_key",
    "fleet_programs",
    "fleet_report",
    "fleet_transport",
    "learner_state",
    "log_dir",
    "program_states",
    "render_programs",
    "render_supervisord",
    "resolve_run_id",
    "start_programs",
    "run_learner",
    "up",
    "wait_running",
]


class FleetError(RuntimeError):
    """supervisord could not start or stop the fleet (the message says which and why)."""


class Program(NamedTuple):
    """One supervised program: its name, argv, start priority, autorestart value and role."""

    name: str
    argv: list[str]
    priority: int
    autorestart: str  # supervisord's: true, false or unexpected
    role: str = ""  # of fleet.roles ("" for a program not of a fleet)
    startsecs: int | None = None  # s: its own supervisord startsecs (None: the fleet's)


TEMPLATES = Path(__file__).resolve().parents[3] / "deploy" / "supervisor"
KEY_FILE = "supervised.key"  # in the run folder: the key exactly as the programs get it
RUN_ID_FILE = "run_id"  # in the run folder: the run id every program of this run uses
RESOLVED = "fleet_resolved.yaml"  # in the run folder: the config every program loads
# the learner's files in its run folder (learner.grpo.runstate.STATE_FILE, learner.grpo.process
# .EPOCH_FILE): either one means the folder holds a learner run that a restart resumes
LEARNER_RUN_FILES = ("learner_state.json", "epoch.json")
_MISREAD = re.compile(r"[\n\r\x00]|\s[;#]")  # what supervisord's ini parser would misread
_RUN_ID = re.compile(r"[0-9A-Za-z_.-]{1,64}")  # also a log folder's name (messages' _RUN_ID)
SERVING_ROLES = ("infer", "workers")  # roles that need the learner's run id and key
# s: the learner's own startsecs. Its start-up is judged by its start line and its crashes
# before it (wait_running) instead: a short run may finish within fleet.startsecs, and an
# exit within startsecs, even 0, is a failed start to supervisord (restarted, then FATAL).
LEARNER_STARTSECS = 1
# what each role's log says once its start-up is over (rl_service.runtime.startlog; the
# router's own)
START_MARK = {
    "router": "navrl router listening on",
    "infer": ": started (",
    "workers": ": started (",
    "learner": ": started (",
}


def _fleet_key(run: Path, env_name: str, generate: bool = True) -> str:
    """The fleet key: ``$env_name``, else ``<run>/fleet.key`` (made here with ``generate``).

    Raises:
        ValueError: Neither is there and ``generate`` is off (a host without the learner
            must use the key of the learner's host).
    """
    key = os.environ.get(env_name)
    if key:
        return key
    path = run / "fleet.key"
    if not path.exists():
        if not generate:
            raise ValueError(
                f"fleet key: ${env_name} is not set and {path} does not exist; a host without "
                f"the learner must use the key of the learner's host (export {env_name}, or "
                "copy that host's <run_dir>/fleet.key here)"
            )
        run.mkdir(parents=True, exist_ok=True)
        _write_private(path, secrets.token_hex(32).encode())
    return path.read_text().strip()


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` readable by its owner alone (mode 0600 from creation)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # an existing file keeps its mode through O_CREAT
        os.write(fd, data)
    finally:
        os.close(fd)


def check_fleet_key(key: str, env_name: str = "NAVRL_FLEET_KEY") -> bytes:
    """The bytes of a fleet key that the supervised programs can be given unchanged.

    Raises:
        ValueError: The key is empty, holds a NUL byte (no environment variable can carry
            one), or is not valid UTF-8 (the programs read it as UTF-8 text).
    """
    if not key:
        raise ValueError(f"fleet key (${env_name}): expected a non-empty key, got ''")
    if "\x00" in key:
        raise ValueError(
            f"fleet key (${env_name}): expected no NUL byte (an environment variable cannot "
            f"hold one), got one at position {key.index(chr(0))}"
        )
    try:
        return key.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise ValueError(
            f"fleet key (${env_name}): expected UTF-8 text, got undecodable bytes at "
            f"position {exc.start}"
        ) from None


def _conf_value(value: str, what: str, percent: bool = True) -> str:
    """``value`` escaped for supervisord (``%`` doubled); refused where it would be misread.

    ``percent=False`` refuses ``%`` instead: supervisord expands log file paths twice, so no
    escape of the run folder (part of every log path) holds in all the places it appears.
    """
    if value != value.strip() or _MISREAD.search(value):
        raise ValueError(
            f"{what}: expected a value supervisord reads back unchanged (no newline or NUL, no "
            f"';' or '#' after whitespace, no space at either end), got {value!r}"
        )
    if not percent and "%" in value:
        raise ValueError(f"{what}: expected no '%' (supervisord expands it), got {value!r}")
    return value.replace("%", "%%")


def resolve_run_id(cfg: NavrlConfig) -> str:
    """The run id every program of this ``up`` gets as ``transport.run_id``.

    The config's when set; else, when the run folder holds a learner run (its state or
    epoch file) and its ``run_id`` file, that run's (a restart resumes the same run); else a
    new random id, so a new run never reuses an old one's.

    Raises:
        ValueError: The config's id cannot name a log folder, or this host runs inference
            servers or workers without the learner and no run id is given (it must be the
            learner's host's: a made-up one would seal messages nobody else opens).
    """
    f, given = cfg.fleet, cfg.transport.run_id
    if given:
        if not _RUN_ID.fullmatch(given):
            raise ValueError(
                f"transport.run_id: expected 1-64 letters, digits, '.', '_' or '-' (navrl up "
                f"names the run's log folder after it), got {given!r}"
            )
        return given
    if "learner" not in f.roles and set(f.roles) & set(SERVING_ROLES):
        raise ValueError(
            "transport.run_id: a host without the learner must use the run id of the learner's "
            "host: copy it from that host's <run_dir>/run_id into this config, or pass --set "
            "transport.run_id=ID"
        )
    run = Path(f.run_dir)
    path = run / RUN_ID_FILE
    resumes = any((run / name).is_file() for name in LEARNER_RUN_FILES)
    if resumes and path.is_file() and _RUN_ID.fullmatch(old := path.read_text().strip()):
        return old
    return uuid.uuid4().hex


def log_dir(run_dir: str | Path, run_id: str) -> Path:
    """``<run_dir>/logs/<run_id>``: the programs' logs of one run."""
    return Path(run_dir).resolve() / "logs" / run_id


def _router_wait_s(startsecs: int) -> float:
    """How long a supervised client waits for the router: half of ``startsecs``.

    So a client that finds no router exits within ``startsecs``: a failed start, which
    supervisord retries ``startretries`` times and then marks FATAL (a later exit would
    count as a crash of a running program and be restarted for ever).
    """
    return startsecs / 2


def fleet_programs(
    cfg: NavrlConfig, config_path: str | Path, iterations: int | None = None
) -> list[Program]:
    """The programs of ``cfg.fleet.roles``: router, inference servers, workers, learner.

    Each loads ``config_path``; clients connect to ``fleet.router``, the router also to
    each of ``fleet.router_connect``. Names and ids carry ``fleet.host`` as a prefix.

    Raises:
        ValueError: An input setting that a selected role needs is empty.
    """
    from rl_service.app.fleet.preflight import ROLE_INPUTS

    f = cfg.fleet
    need = {name: role for role in f.roles for name, _ in ROLE_INPUTS.get(role, ())}
    missing = [
        k for k in ("sft_checkpoint", "tokenizer", "pool") if k in need and not getattr(f, k)
    ]
    if missing:
        raise ValueError(f"fleet: set {', '.join('fleet.' + k for k in missing)} to launch")
    pre = f"{f.host}-" if f.host else ""
    run = Path(f.run_dir).resolve()
    base = [sys.executable, "-m", "rl_service.app.cli"]
    conf = ["--config", str(Path(config_path).resolve())]
    conn = ["--connect", f.router, "--router-wait", f"{_router_wait_s(f.startsecs):g}", *conf]
    progs = []
    if "router" in f.roles:
        argv = [*base, "router", "--listen", f.router]
        argv += [x for ep in f.router_connect for x in ("--connect", ep)]
        progs.append(Program(f"{pre}router", [*argv, *conf], 1, "true", "router"))
    sft = str(Path(f.sft_checkpoint).resolve()) if f.sft_checkpoint else ""
    if "infer" in f.roles:
        for i in range(f.num_infer_servers):
            name = f"{pre}infer{i}"
            argv = [*base, "infer-server", "--id", name, "--checkpoint", sft, *conn]
            progs.append(Program(name, argv, 10, "true", "infer"))
    if "workers" in f.roles:
        tokenizer = str(Path(f.tokenizer).resolve())
        for i in range(f.num_sim_workers):
            name = f"{pre}worker{i}"
            argv = [*base, "sim-worker", "--id", name, "--tokenizer", tokenizer, *conn]
            progs.append(Program(name, argv, 20, "true", "workers"))
    if "learner" in f.roles:
        learner = [*base, "learner", "--id", f"{pre}learner0", "--run-dir", str(run)]
        learner += ["--checkpoint", sft, "--pool", str(Path(f.pool).resolve()), *conn]
        if iterations is not None:
            learner += ["--iterations", str(iterations)]
        # LEARNER_STARTSECS: a tiny run can end (exit 0) within fleet.startsecs, which
        # supervisord would count as a failed start and restart (a new epoch each time)
        progs.append(
            Program(f"{pre}learner", learner, 30, "unexpected", "learner", LEARNER_STARTSECS)
        )
    return progs


def render_programs(
    run: str | Path,
    programs: Sequence[Program],
    key_env: str,
    key_file: str | Path,
    cwd: str | Path | None = None,
    logs: str | Path | None = None,
    startsecs: int = DEFAULT_STARTSECS,
    startretries: int = 3,
) -> str:
    """The supervisord config text running ``programs``, each given the key of ``key_file``.

    Every command runs through :func:`exec_with_key`, which sets ``$key_env`` to the bytes
    of ``key_file`` and execs the program; the key itself is not in the text. Each
    program's output goes to ``<logs>/<name>.log`` (``logs`` defaults to ``<run>/logs``).

    Raises:
        ValueError: A path or argument supervisord would misread (see :func:`_conf_value`).
    """
    run = Path(run).resolve()
    shim = [
        sys.executable,
        "-m",
        "rl_service.app.fleet.launch",
        key_env,
        str(Path(key_file).resolve()),
        "--",
    ]
    program = Template((TEMPLATES / "program.tmpl").read_text())
    rundir = _conf_value(str(run), "fleet.run_dir", percent=False)
    logdir = _conf_value(str(Path(logs or run / "logs").resolve()), "log folder", percent=False)
    blocks = [
        program.substitute(
            name=_conf_value(p.name, "program name"),
            command=_conf_value(shlex.join([*shim, *p.argv]), f"command of {p.name}"),
            cwd=_conf_value(str(Path(cwd or Path.cwd()).resolve()), "working directory"),
            environment='MUJOCO_GL="egl",PYTHONUNBUFFERED="1"',
            autorestart=p.autorestart,
            priority=p.priority,
            startsecs=int(startsecs if p.startsecs is None else p.startsecs),
            startretries=int(startretries),
            logs=logdir,
        )
        for p in programs
    ]
    return Template((TEMPLATES / "fleet.conf.tmpl").read_text()).substitute(
        run=rundir, programs="\n".join(blocks)
    )


def render_supervisord(
    cfg: NavrlConfig, config_path: str | Path, key_file: str | Path, iterations: int | None = None
) -> str:
    """The supervisord config text for the fleet of ``cfg``, its key read from ``key_file``."""
    f = cfg.fleet
    return render_programs(
        f.run_dir,
        fleet_programs(cfg, config_path, iterations),
        cfg.transport.shared_key_env,
        key_file,
        logs=log_dir(f.run_dir, cfg.transport.run_id) if cfg.transport.run_id else None,
        startsecs=f.startsecs,
        startretries=f.startretries,
    )


def up(
    cfg: NavrlConfig, config_path: str | Path, iterations: int | None = None, wait: bool = True
) -> Path:
    """Check the inputs, render the config into the run folder, start supervisord.

    Writes ``<run_dir>/run_id`` and ``<run_dir>/fleet_resolved.yaml`` (``cfg`` with its run
    id: what every program loads; ``config_path`` is named in its header). With ``wait``,
    returns once every program is RUNNING and has written its start line (see
    :func:`wait_running`). Returns the conf path.

    Raises:
        ValueError: An input check failed (:func:`rl_service.app.fleet.preflight.check_inputs`), a
            run id or fleet key that cannot be used (:func:`resolve_run_id`,
            :func:`check_fleet_key`), or a path supervisord would misread; nothing is
            started.
        FleetError: A program went FATAL (the fleet is stopped again; the error holds the
            last lines of its log) or supervisord did not start.
    """
    from rl_service.app.fleet.preflight import check_inputs

    f = cfg.fleet
    check_inputs(cfg)
    run_id = resolve_run_id(cfg)
    cfg = replace(cfg, transport=replace(cfg.transport, run_id=run_id))
    run = Path(f.run_dir).resolve()
    env_name = cfg.transport.shared_key_env
    key = _fleet_key(run, env_name, generate="learner" in f.roles)
    check_fleet_key(key, env_name)
    resolved = run / RESOLVED
    programs = fleet_programs(cfg, resolved, iterations)
    logs = log_dir(run, run_id)
    render_programs(run, programs, env_name, run / KEY_FILE, logs=logs)  # refuse before writing
    run.mkdir(parents=True, exist_ok=True)
    (run / RUN_ID_FILE).write_text(run_id + "\n")
    resolved.write_text(
        f"# written by `navrl up {config_path}`: the config every program of run {run_id} "
        "loads\n" + dump_config(cfg)
    )
    logs.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    for p in programs:  # a resumed run's logs go on in the same files: mark each start
        with (logs / f"{p.name}.log").open("a") as log:
            log.write(f"--- navrl up {stamp}: run {run_id}, program {p.name} ---\n")
    path = start_programs(
        run, programs, env_name, key, logs=logs, startsecs=f.startsecs,
        startretries=f.startretries,
    )  # fmt: skip
    if wait:
        try:
            names, marks = (
                [p.name for p in programs],
                {p.name: START_MARK[p.role] for p in programs},
            )
            wait_running(
                run, names, f.startsecs, f.startretries, ready=marks, timeout_s=f.ready_timeout_s
            )
        except FleetError:
            down(run)
            raise
    return path


def start_programs(
    run: str | Path,
    programs: Sequence[Program],
    key_env: str,
    key: str,
    logs: str | Path | None = None,
    startsecs: int = DEFAULT_STARTSECS,
    startretries: int = 3,
) -> Path:
    """Write ``<run>/supervised.key`` and ``<run>/supervisord.conf`` and start supervisord.

    What ``up`` does once it knows the programs; returns the conf path. supervisord forks
    into the background; its programs are still starting when this returns.

    Raises:
        ValueError: The key or a path cannot be passed unchanged; nothing is written.
        FleetError: supervisord did not start (its words are in the message).
    """
    run = Path(run).resolve()
    data = check_fleet_key(key, key_env)
    text = render_programs(
        run, programs, key_env, run / KEY_FILE, logs=logs, startsecs=startsecs,
        startretries=startretries,
    )  # fmt: skip
    (run / "logs").mkdir(parents=True, exist_ok=True)
    Path(logs or run / "logs").mkdir(parents=True, exist_ok=True)
    _write_private(run / KEY_FILE, data)
    path = run / "supervisord.conf"
    path.write_text(text)
    done = subprocess.run(
        [sys.executable, "-m", "supervisor.supervisord", "-c", str(path)],
        capture_output=True,
        text=True,
    )
    if done.returncode:
        said = (done.stdout + done.stderr).strip().splitlines()
        raise FleetError(f"supervisord -c {path} did not start: {said[-1] if said else ''}")
    return path


def _rpc(run: Path):
    """The XML-RPC interface of supervisord on the run folder's unix socket."""
    from xmlrpc.client import ServerProxy

    from supervisor.xmlrpc import SupervisorTransport

    url = f"unix://{run / 'supervisor.sock'}"
    return ServerProxy("http://127.0.0.1", transport=SupervisorTransport(None, None, url))


def program_states(run_dir: str | Path) -> dict[str, dict]:
    """The supervisord info of each program of a run folder (``statename``, ``pid``, ...).

    Raises:
        FleetError: No supervisord answers in ``run_dir``.
    """
    run = Path(run_dir).resolve()
    try:
        return {p["name"]: p for p in _rpc(run).supervisor.getAllProcessInfo()}
    except OSError as exc:
        raise FleetError(f"no fleet running in {run_dir} ({exc.strerror or exc})") from None


def _last_lines(path: str | Path, n: int = 12) -> list[str]:
    """The last ``n`` lines of a log (its last start's, after the ``navrl up`` marker)."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 64 * 1024))
            lines = f.read().decode("utf-8", "replace").splitlines()
    except OSError:
        return []
    lines = [x for x in lines if x.strip()]
    marks = [i for i, x in enumerate(lines) if x.startswith("--- navrl up ")]
    if marks:
        lines = lines[marks[-1] + 1 :]
    return lines[-n:]


def _fatal(info: dict, startsecs: int, startretries: int) -> FleetError:
    """The error naming a FATAL program, with its log's last lines."""
    log = info.get("stdout_logfile") or ""
    tail = _last_lines(log) if log else []
    said = "\n".join("    " + x for x in tail) or "    (its log is empty)"
    return FleetError(
        f"{info['name']} went FATAL: it exited within startsecs ({startsecs} s) "
        f"{startretries + 1} times in a row ({info.get('spawnerr') or 'exited too quickly'}); "
        f"the last lines of {log}:\n{said}"
    )


def _crash_loop(info: dict, crashes: int) -> FleetError:
    """The error naming a program that kept crashing before its start line (not FATAL)."""
    log = info.get("stdout_logfile") or ""
    said = "\n".join("    " + x for x in _last_lines(log)) or "    (its log is empty)"
    return FleetError(
        f"{info['name']} crashed {crashes} times before its start line (supervisord restarts "
        f"it, as it ran longer than its startsecs); the last lines of {log}:\n{said}"
    )


def _started(info: dict) -> bool:
    """RUNNING, or EXITED with status 0 (a learner done with its iterations)."""
    state = info.get("statename")
    return state == "RUNNING" or (state == "EXITED" and info.get("exitstatus") == 0)


def _said(log: str | Path, mark: str) -> bool:
    """Whether the last start in ``log`` (after the ``navrl up`` marker) wrote ``mark``."""
    return any(mark in x for x in _last_lines(log, n=10_000))


def wait_running(
    run_dir: str | Path,
    names: Sequence[str],
    startsecs: int = DEFAULT_STARTSECS,
    startretries: int = 3,
    poll_s: float = 0.2,
    ready: dict[str, str] | None = None,
    timeout_s: float | None = None,
) -> None:
    """Return once every program of ``names`` is RUNNING (or EXITED as expected).

    With ``ready`` (program name -> text), a program counts once its log's last start has
    also written that text (its start line: a start-up that outlasts ``startsecs`` is not
    over when supervisord calls it RUNNING, and a crash in it is a restart, not a failed
    start), and one that crashed more than ``startretries`` times without writing it fails
    the wait as FATAL would. Waits at most ``timeout_s``, by default as long as supervisord
    can take to give a program up (each of ``startretries + 1`` starts lasts up to
    ``startsecs``, the n-th retry waits n s).

    Raises:
        FleetError: A program went FATAL or kept crashing before its start line (naming it,
            with its log's last lines), or some are still not running (or silent) after
            that time.
    """
    run = Path(run_dir).resolve()
    if timeout_s is None:
        timeout_s = (startretries + 1) * (startsecs + 1) + startretries * (startretries + 1) / 2
        timeout_s += 10
    deadline, ready = time.monotonic() + timeout_s, ready or {}
    states: dict[str, dict] = {}
    pending = list(names)
    while time.monotonic() < deadline:
        try:
            states = program_states(run)
        except FleetError:  # supervisord's socket not up yet
            time.sleep(poll_s)
            continue
        crashed = _crashes(run) if ready else {}
        for name in names:
            info = states.get(name, {})
            if info.get("statename") == "FATAL":
                raise _fatal(info, startsecs, startretries)
            silent = name in ready and not _said(info.get("stdout_logfile", ""), ready[name])
            if silent and crashed.get(name, 0) > startretries:  # a crash loop in its start-up
                raise _crash_loop(info, crashed[name])
        pending = [
            n for n in names
            if not _started(info := states.get(n, {}))
            or (n in ready and not _said(info.get("stdout_logfile", ""), ready[n]))
        ]  # fmt: skip
        if not pending:
            return
        time.sleep(poll_s)
    late = [
        f"{n} {states.get(n, {}).get('statename', 'UNKNOWN')}"
        + (" (no start line yet)" if _started(states.get(n, {})) else "")
        for n in pending
    ]
    raise FleetError(
        f"programs of {run} not started after {timeout_s:g} s: {', '.join(late)} (see their "
        "logs; on a loaded host raise fleet.ready_timeout_s and fleet.startsecs)"
    )


def _crashes(run: Path) -> dict[str, int]:
    """Unexpected exits of each program since supervisord last started (its own log).

    A program that crashes after ``startsecs`` is restarted for ever and never FATAL: this
    is how ``navrl status`` shows it.
    """
    try:
        text = (run / "logs" / "supervisord.log").read_text(errors="replace")
    except OSError:
        return {}
    text = text[text.rfind("supervisord started with pid") :]
    out: dict[str, int] = {}
    for name in re.findall(r"exited: (\S+) \(exit status \d+; not expected\)", text):
        out[name] = out.get(name, 0) + 1
    return out


def fleet_report(run_dir: str | Path) -> str:
    """The supervised programs of a run folder and their states; "" when no fleet runs.

    A program that is FATAL, in BACKOFF, EXITED with an unexpected status or restarted after
    crashing (counted in supervisord's log) is followed by the last lines of its log.
    """
    run = Path(run_dir).resolve()
    from rl_service.app.fleet.preflight import fleet_running

    if not fleet_running(run):
        return ""
    try:
        states = program_states(run)
    except FleetError:
        return ""
    run_id = (run / RUN_ID_FILE).read_text().strip() if (run / RUN_ID_FILE).is_file() else "?"
    crashes = _crashes(run)
    rows = [("program", "state", "supervisord says")]
    for n, i in sorted(states.items()):
        said = i.get("description", "")
        if crashes.get(n):
            said += f" ({crashes[n]} unexpected exits since the fleet started)"
        rows.append((n, i["statename"], said))
    widths = [max(len(r[i]) for r in rows) for i in range(2)]
    lines = [f"fleet of {run} (run {run_id}):"]
    lines += [f"  {r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[2]}" for r in rows]
    for name, info in sorted(states.items()):
        bad = info["statename"] in ("FATAL", "BACKOFF") or (
            info["statename"] == "EXITED" and info.get("exitstatus")
        )
        if (bad or crashes.get(name)) and info.get("stdout_logfile"):
            what = info["statename"] if bad else "restarted after crashing"
            lines.append(f"{name} is {what}; the last lines of {info['stdout_logfile']}:")
            lines += ["    " + x for x in _last_lines(info["stdout_logfile"])]
    return "\n".join(x.rstrip() for x in lines)


def fleet_transport(cfg: NavrlConfig) -> NavrlConfig:
    """``cfg`` as a program of the fleet ``navrl up`` started in ``fleet.run_dir`` sees it.

    For a client of the fleet on its host (``navrl status``): a ``transport.run_id`` left
    empty becomes the run's (``<run_dir>/run_id``), and an unset fleet key variable is set
    from ``<run_dir>/supervised.key``. Without those files, ``cfg`` is returned unchanged.
    """
    run = Path(cfg.fleet.run_dir)
    if not cfg.transport.run_id and (run / RUN_ID_FILE).is_file():
        run_id = (run / RUN_ID_FILE).read_text().strip()
        cfg = replace(cfg, transport=replace(cfg.transport, run_id=run_id))
    env = cfg.transport.shared_key_env
    if not os.environ.get(env) and (run / KEY_FILE).is_file():
        os.environb[os.fsencode(env)] = (run / KEY_FILE).read_bytes()
    return cfg


def down(run_dir: str | Path, timeout_s: float = 60.0) -> None:
    """Stop the fleet of a run folder and wait until supervisord has exited.

    Every program gets SIGINT (and stops cleanly); supervisord exits after them.
    supervisorctl's own words go to stderr: the stdout of ``navrl quickstart`` is its JSON
    report.

    Raises:
        FileNotFoundError: No fleet was started in ``run_dir``.
        FleetError: supervisorctl could not shut it down (its message is in the error), or
            supervisord still runs ``timeout_s`` after the shutdown.
    """
    path = Path(run_dir).resolve() / "supervisord.conf"
    if not path.is_file():
        raise FileNotFoundError(f"no supervisord.conf in {run_dir}: was the fleet started there?")
    pid_file = path.parent / "supervisord.pid"
    pid = int(pid_file.read_text()) if pid_file.is_file() else None
    done = subprocess.run(
        [sys.executable, "-m", "supervisor.supervisorctl", "-c", str(path), "shutdown"],
        capture_output=True,
        text=True,
    )
    said = (done.stdout + done.stderr).strip()
    if done.returncode:
        raise FleetError(f"supervisorctl shutdown for {path} failed ({done.returncode}): {said}")
    if said:  # supervisorctl's "Shut down": to stderr, so stdout stays the command's report
        print(f"navrl down: {said}", file=sys.stderr)
    deadline = time.monotonic() + timeout_s
    while pid is not None and time.monotonic() < deadline:  # shutdown returns before it is done
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    if pid is not None:
        raise FleetError(f"supervisord (pid {pid}) still running {timeout_s} s after shutdown")


def exec_with_key(argv: Sequence[str]) -> NoReturn:
    """Run ``COMMAND...`` with ``$ENV_NAME`` set to the bytes of ``KEY_FILE``.

    ``argv`` is ``[ENV_NAME, KEY_FILE, "--", COMMAND...]``: the command line that
    :func:`render_programs` writes; not a user command. The process is replaced (exec), so
    supervisord's signals reach the program itself.

    Raises:
        SystemExit: ``argv`` is not of that form (exit status 2).
    """
    if len(argv) < 4 or argv[2] != "--":
        print(
            "usage: python -m rl_service.app.fleet.launch ENV_NAME KEY_FILE -- COMMAND...; "
            f"got {list(argv)}",
            file=sys.stderr,
        )
        raise SystemExit(2)
    name, key_file, _, *command = argv
    env = dict(os.environb)
    env[os.fsencode(name)] = Path(key_file).read_bytes()
    os.execve(command[0], command, env)


if __name__ == "__main__":
    exec_with_key(sys.argv[1:])


def learner_state(run_dir: str | Path, name: str = "learner") -> str:
    """The supervisord state of the learner program ``name`` of a run folder (RUNNING, ...)."""
    try:
        info = program_states(run_dir).get(name)
    except FleetError:
        return "UNKNOWN"
    return info["statename"] if info else "UNKNOWN"


def run_learner(cfg: NavrlConfig, config_path: str | Path, on_poll=None, poll_s: float = 5.0):
    """``up`` the fleet, wait until its learner has exited (its iterations done), ``down``.

    Args:
        cfg: The resolved fleet config (``fleet.run_dir`` holds the run; it must run the
            learner).
        config_path: The config file ``cfg`` came from (named in the resolved config).
        on_poll: Called with no argument every ``poll_s`` (progress lines).
        poll_s: Seconds between polls of supervisord.

    Raises:
        FleetError: A program went FATAL at start, or the learner did later (it kept
            crashing; its log is in the run folder).
    """
    run = Path(cfg.fleet.run_dir)
    name = f"{cfg.fleet.host}-learner" if cfg.fleet.host else "learner"
    up(cfg, config_path)
    try:
        while True:
            time.sleep(poll_s)  # the learner exits when done; supervisord reports it EXITED
            if on_poll is not None:
                on_poll()
            state = learner_state(run, name)
            if state == "FATAL":
                info = program_states(run)[name]
                raise _fatal(info, cfg.fleet.startsecs, cfg.fleet.startretries)
            if state == "EXITED":
                return
    finally:
        down(run)
