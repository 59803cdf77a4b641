"""``navrl up`` / ``navrl down``: a fleet under supervisord, rendered from the config.

``up`` writes ``<run_dir>/supervisord.conf`` from ``deploy/supervisor/*.tmpl``: the router,
``fleet.num_infer_servers`` inference servers, ``fleet.num_sim_workers`` simulator workers
and the learner, all with autorestart (a restarted learner resumes from its checkpoint state),
SIGINT as stop signal, one log per program; then starts supervisord. The fleet's HMAC key is
taken from ``$NAVRL_FLEET_KEY`` or generated into ``<run_dir>/fleet.key`` (mode 0600).
``down`` shuts supervisord down (each process stops cleanly on SIGINT).

The key never enters supervisord.conf: supervisord's ``environment=`` strips quote
characters at the ends of values, cuts them at ``;`` / ``#`` comments and expands ``%``, so
no quoting carries every key. ``up`` writes it byte for byte into
``<run_dir>/supervised.key`` (mode 0600), and each program's command runs through
``python -m rl_service.launch ENV_NAME KEY_FILE -- COMMAND...`` (:func:`exec_with_key`),
which puts the file's bytes into the environment variable and execs the program, so the
key arrives unchanged whatever its bytes. A key that no environment variable can carry (a
NUL byte), that is not UTF-8 (the programs encode it so) or that is empty is an error at
``up``. Paths and commands written into the config have ``%`` escaped (the run folder,
part of log paths that supervisord expands twice, must have none) and are refused when
supervisord would misread them (a newline, or a ``;`` / ``#`` after whitespace).

Offers:
    render_supervisord, render_programs, fleet_programs, check_fleet_key, exec_with_key,
    start_programs, up, down, run_learner (up, wait for the learner to finish, down),
    learner_state, FleetError, Program.
"""

from __future__ import annotations

import os
import re
import secrets
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from string import Template
from typing import NamedTuple, NoReturn

from rl_service.config import NavrlConfig

__all__ = [
    "FleetError",
    "Program",
    "check_fleet_key",
    "down",
    "exec_with_key",
    "fleet_programs",
    "learner_state",
    "render_programs",
    "render_supervisord",
    "start_programs",
    "run_learner",
    "up",
]


class FleetError(RuntimeError):
    """supervisord could not start or stop the fleet (the message says which and why)."""


class Program(NamedTuple):
    """One supervised program: its name, argv, start priority and autorestart value."""

    name: str
    argv: list[str]
    priority: int
    autorestart: str  # supervisord's: true, false or unexpected


TEMPLATES = Path(__file__).resolve().parent.parent / "deploy" / "supervisor"
KEY_FILE = "supervised.key"  # in the run folder: the key exactly as the programs get it
_MISREAD = re.compile(r"[\n\r\x00]|\s[;#]")  # what supervisord's ini parser would misread


def _fleet_key(run: Path, env_name: str) -> str:
    key = os.environ.get(env_name)
    if key:
        return key
    path = run / "fleet.key"
    if not path.exists():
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


def fleet_programs(
    cfg: NavrlConfig, config_path: str | Path, iterations: int | None = None
) -> list[Program]:
    """The programs of the fleet of ``cfg``: router, inference servers, workers, learner."""
    f = cfg.fleet
    missing = [k for k in ("sft_checkpoint", "tokenizer", "pool") if not getattr(f, k)]
    if missing:
        raise ValueError(f"fleet: set {', '.join('fleet.' + k for k in missing)} to launch")
    run = Path(f.run_dir).resolve()
    base = [sys.executable, "-m", "rl_service.cli"]
    conf = ["--config", str(Path(config_path).resolve())]
    conn = ["--connect", f.router]
    sft = str(Path(f.sft_checkpoint).resolve())
    progs = [Program("router", [*base, "router", "--listen", f.router, *conf], 1, "true")]
    for i in range(f.num_infer_servers):
        argv = [*base, "infer-server", "--id", f"infer{i}", "--checkpoint", sft, *conn, *conf]
        progs.append(Program(f"infer{i}", argv, 10, "true"))
    tokenizer = str(Path(f.tokenizer).resolve())
    for i in range(f.num_sim_workers):
        argv = [*base, "sim-worker", "--id", f"worker{i}", "--tokenizer", tokenizer, *conn, *conf]
        progs.append(Program(f"worker{i}", argv, 20, "true"))
    learner = [*base, "learner", "--run-dir", str(run), "--checkpoint", sft]
    learner += ["--pool", str(Path(f.pool).resolve()), *conn, *conf]
    if iterations is not None:
        learner += ["--iterations", str(iterations)]
    progs.append(Program("learner", learner, 30, "unexpected"))
    return progs


def render_programs(
    run: str | Path,
    programs: Sequence[Program],
    key_env: str,
    key_file: str | Path,
    cwd: str | Path | None = None,
) -> str:
    """The supervisord config text running ``programs``, each given the key of ``key_file``.

    Every command runs through :func:`exec_with_key`, which sets ``$key_env`` to the bytes
    of ``key_file`` and execs the program; the key itself is not in the text.

    Raises:
        ValueError: A path or argument supervisord would misread (see :func:`_conf_value`).
    """
    run = Path(run).resolve()
    shim = [sys.executable, "-m", "rl_service.launch", key_env, str(Path(key_file).resolve()), "--"]
    program = Template((TEMPLATES / "program.tmpl").read_text())
    rundir = _conf_value(str(run), "fleet.run_dir", percent=False)
    blocks = [
        program.substitute(
            name=_conf_value(p.name, "program name"),
            command=_conf_value(shlex.join([*shim, *p.argv]), f"command of {p.name}"),
            cwd=_conf_value(str(Path(cwd or Path.cwd()).resolve()), "working directory"),
            environment='MUJOCO_GL="egl",PYTHONUNBUFFERED="1"',
            autorestart=p.autorestart,
            priority=p.priority,
            run=rundir,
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
    return render_programs(
        cfg.fleet.run_dir,
        fleet_programs(cfg, config_path, iterations),
        cfg.transport.shared_key_env,
        key_file,
    )


def up(cfg: NavrlConfig, config_path: str | Path, iterations: int | None = None) -> Path:
    """Render the config into the run folder and start supervisord; returns the conf path.

    Raises:
        ValueError: A fleet key that cannot be passed unchanged (:func:`check_fleet_key`),
            or a path supervisord would misread; nothing is started.
    """
    run = Path(cfg.fleet.run_dir).resolve()
    (run / "logs").mkdir(parents=True, exist_ok=True)
    env_name = cfg.transport.shared_key_env
    programs = fleet_programs(cfg, config_path, iterations)
    return start_programs(run, programs, env_name, _fleet_key(run, env_name))


def start_programs(run: str | Path, programs: Sequence[Program], key_env: str, key: str) -> Path:
    """Write ``<run>/supervised.key`` and ``<run>/supervisord.conf`` and start supervisord.

    What ``up`` does once it knows the programs; returns the conf path.

    Raises:
        ValueError: The key or a path cannot be passed unchanged; nothing is written.
        subprocess.CalledProcessError: supervisord did not start.
    """
    run = Path(run).resolve()
    data = check_fleet_key(key, key_env)
    text = render_programs(run, programs, key_env, run / KEY_FILE)
    (run / "logs").mkdir(parents=True, exist_ok=True)
    _write_private(run / KEY_FILE, data)
    path = run / "supervisord.conf"
    path.write_text(text)
    subprocess.run([sys.executable, "-m", "supervisor.supervisord", "-c", str(path)], check=True)
    return path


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
            f"usage: python -m rl_service.launch ENV_NAME KEY_FILE -- COMMAND...; got {list(argv)}",
            file=sys.stderr,
        )
        raise SystemExit(2)
    name, key_file, _, *command = argv
    env = dict(os.environb)
    env[os.fsencode(name)] = Path(key_file).read_bytes()
    os.execve(command[0], command, env)


if __name__ == "__main__":
    exec_with_key(sys.argv[1:])


def learner_state(run_dir: str | Path) -> str:
    """``supervisorctl status learner`` of a fleet's run folder (RUNNING, EXITED, FATAL...)."""
    run = Path(run_dir).resolve()
    out = subprocess.run(
        [sys.executable, "-m", "supervisor.supervisorctl", "-c", str(run / "supervisord.conf")]
        + ["status", "learner"],
        capture_output=True,
        text=True,
    ).stdout
    for state in ("RUNNING", "STARTING", "BACKOFF", "STOPPED", "EXITED", "FATAL"):
        if state in out:
            return state
    return "UNKNOWN"


def run_learner(cfg: NavrlConfig, config_path: str | Path, on_poll=None, poll_s: float = 5.0):
    """``up`` the fleet, wait until its learner has exited (its iterations done), ``down``.

    Args:
        cfg: The resolved fleet config (``fleet.run_dir`` holds the run).
        config_path: The config file the programs load.
        on_poll: Called with no argument every ``poll_s`` (progress lines).
        poll_s: Seconds between polls of supervisord.

    Raises:
        FleetError: The learner went FATAL (it kept crashing; its log is in the run folder).
    """
    run = Path(cfg.fleet.run_dir)
    up(cfg, config_path)
    try:
        while True:
            time.sleep(poll_s)  # the learner exits when done; supervisord reports it EXITED
            if on_poll is not None:
                on_poll()
            state = learner_state(run)
            if state == "FATAL":
                raise FleetError(
                    f"the learner of {run} went FATAL: see {run / 'logs' / 'learner.log'}"
                )
            if state == "EXITED":
                return
    finally:
        down(run)
