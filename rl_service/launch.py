"""``navrl up`` / ``navrl down``: a fleet under supervisord, rendered from the config.

``up`` writes ``<run_dir>/supervisord.conf`` from ``deploy/supervisor/*.tmpl``: the router,
``fleet.num_infer_servers`` inference servers, ``fleet.num_sim_workers`` simulator workers
and the learner, all with autorestart (a restarted learner resumes from its checkpoint state),
SIGINT as stop signal, one log per program; then starts supervisord. The fleet's HMAC key is
taken from ``$NAVRL_FLEET_KEY`` or generated into ``<run_dir>/fleet.key`` (mode 0600).
``down`` shuts supervisord down (each process stops cleanly on SIGINT).

Offers:
    render_supervisord, up, down, FleetError.
"""

from __future__ import annotations

import os
import secrets
import shlex
import subprocess
import sys
import time
from pathlib import Path
from string import Template

from rl_service.config import NavrlConfig

__all__ = ["FleetError", "down", "render_supervisord", "up"]


class FleetError(RuntimeError):
    """supervisord could not start or stop the fleet (the message says which and why)."""


TEMPLATES = Path(__file__).resolve().parent.parent / "deploy" / "supervisor"


def _fleet_key(run: Path, env_name: str) -> str:
    key = os.environ.get(env_name)
    if key:
        return key
    path = run / "fleet.key"
    if not path.exists():
        path.write_text(secrets.token_hex(32))
        path.chmod(0o600)
    return path.read_text().strip()


def render_supervisord(
    cfg: NavrlConfig, config_path: str | Path, key: str, iterations: int | None = None
) -> str:
    """The supervisord config text for the fleet of ``cfg``."""
    f = cfg.fleet
    missing = [k for k in ("sft_checkpoint", "tokenizer", "pool") if not getattr(f, k)]
    if missing:
        raise ValueError(f"fleet: set {', '.join('fleet.' + k for k in missing)} to launch")
    run = Path(f.run_dir).resolve()
    base = [sys.executable, "-m", "rl_service.cli"]
    conf = ["--config", str(Path(config_path).resolve())]
    conn = ["--connect", f.router]
    env = f'{cfg.transport.shared_key_env}="{key}",MUJOCO_GL="egl",PYTHONUNBUFFERED="1"'
    progs = [("router", [*base, "router", "--listen", f.router, *conf], 1, "true")]
    for i in range(f.num_infer_servers):
        progs.append(
            (
                f"infer{i}",
                [
                    *base,
                    "infer-server",
                    "--id",
                    f"infer{i}",
                    "--checkpoint",
                    str(Path(f.sft_checkpoint).resolve()),
                    *conn,
                    *conf,
                ],
                10,
                "true",
            )
        )
    for i in range(f.num_sim_workers):
        progs.append(
            (
                f"worker{i}",
                [
                    *base,
                    "sim-worker",
                    "--id",
                    f"worker{i}",
                    "--tokenizer",
                    str(Path(f.tokenizer).resolve()),
                    *conn,
                    *conf,
                ],
                20,
                "true",
            )
        )
    learner = [
        *base,
        "learner",
        "--run-dir",
        str(run),
        "--checkpoint",
        str(Path(f.sft_checkpoint).resolve()),
        "--pool",
        str(Path(f.pool).resolve()),
        *conn,
        *conf,
    ]
    if iterations is not None:
        learner += ["--iterations", str(iterations)]
    progs.append(("learner", learner, 30, "unexpected"))
    program = Template((TEMPLATES / "program.tmpl").read_text())
    blocks = [
        program.substitute(
            name=n,
            command=shlex.join(c),
            cwd=str(Path.cwd()),
            environment=env,
            autorestart=a,
            priority=p,
            run=str(run),
        )
        for n, c, p, a in progs
    ]
    return Template((TEMPLATES / "fleet.conf.tmpl").read_text()).substitute(
        run=str(run), programs="\n".join(blocks)
    )


def up(cfg: NavrlConfig, config_path: str | Path, iterations: int | None = None) -> Path:
    """Render the config into the run folder and start supervisord; returns the conf path."""
    run = Path(cfg.fleet.run_dir).resolve()
    (run / "logs").mkdir(parents=True, exist_ok=True)
    key = _fleet_key(run, cfg.transport.shared_key_env)
    path = run / "supervisord.conf"
    path.write_text(render_supervisord(cfg, config_path, key, iterations))
    path.chmod(0o600)  # it holds the fleet key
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
