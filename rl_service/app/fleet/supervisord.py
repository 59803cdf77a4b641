"""supervisord for a fleet: render its config, start it, wait for its programs, read states.

:func:`render_programs` writes the supervisord config text of a list of
:class:`~rl_service.app.fleet.programs.Program` from ``deploy/supervisor/*.tmpl``, each
command run through the key shim (:func:`rl_service.app.fleet.keys.exec_with_key`). Paths
and commands written into the config have ``%`` escaped (the run folder, part of log paths
that supervisord expands twice, must have none) and are refused when supervisord would
misread them (a newline, or a ``;`` / ``#`` after whitespace). :func:`start_programs` starts
supervisord on it; :func:`wait_running` waits until every program is RUNNING and has
written its start line (:mod:`rl_service.runtime.startlog`), failing with the last lines of
the log of a program that went FATAL or kept crashing; :func:`program_states` and
:func:`fleet_report` read what supervisord says; :func:`down` shuts it down.

Offers:
    render_programs, render_supervisord, start_programs, program_states, wait_running,
    fatal_error, fleet_report, down, FleetError, TEMPLATES.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from string import Template

from rl_service.app.fleet.keys import KEY_FILE, RUN_ID_FILE, check_fleet_key, log_dir, write_private
from rl_service.app.fleet.programs import Program, fleet_programs
from rl_service.config import STARTSECS as DEFAULT_STARTSECS
from rl_service.config import NavrlConfig

__all__ = [
    "TEMPLATES",
    "FleetError",
    "down",
    "fatal_error",
    "fleet_report",
    "program_states",
    "render_programs",
    "render_supervisord",
    "start_programs",
    "wait_running",
]


class FleetError(RuntimeError):
    """supervisord could not start or stop the fleet (the message says which and why)."""


TEMPLATES = Path(__file__).resolve().parents[3] / "deploy" / "supervisor"
_MISREAD = re.compile(r"[\n\r\x00]|\s[;#]")  # what supervisord's ini parser would misread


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
    write_private(run / KEY_FILE, data)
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


def fatal_error(info: dict, startsecs: int, startretries: int) -> FleetError:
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
                raise fatal_error(info, startsecs, startretries)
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
