"""A fleet of role processes on this machine, without supervisord: start, watch, stop.

:class:`LocalFleet` starts each program (its argv from :mod:`rl_service.app.fleet.programs`)
with its output in ``<run>/logs/<name>.log``, the router first (returning once it listens),
tells which exited, and stops them all with SIGINT, the router last, keeping their exit
statuses. ``navrl bench learn`` runs each arm's fleet this way.

Offers:
    LocalFleet.
"""

from __future__ import annotations

import signal
import subprocess
import threading
from pathlib import Path
from typing import Any

__all__ = ["LocalFleet"]


class LocalFleet:
    """The processes of one arm: started in order, stopped with SIGINT, exit codes kept."""

    def __init__(self, run: Path, env: dict[str, str]) -> None:
        self.run, self.env = run, env
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Any] = {}
        self.exit_codes: dict[str, int | str] = {}
        self.copier: threading.Thread | None = None
        (run / "logs").mkdir(parents=True, exist_ok=True)

    def spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        """Start ``argv`` (a role's, from :mod:`.programs`); its output to ``logs/<name>.log``."""
        self.logs[name] = open(self.run / "logs" / f"{name}.log", "w")  # noqa: SIM115
        p = subprocess.Popen(argv, env=self.env, stdout=self.logs[name], stderr=subprocess.STDOUT)
        self.procs[name] = p
        return p

    def spawn_router(self, argv: list[str]) -> None:
        """Start the router (``router_argv``); return once it listens (its first line says so)."""
        p = subprocess.Popen(
            argv, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        self.procs["router"] = p
        log = self.logs["router"] = open(self.run / "logs" / "router.log", "w")  # noqa: SIM115
        line = p.stdout.readline()  # blocks until it listens (or exits)
        log.write(line)
        log.flush()
        if "listening" not in line:
            raise RuntimeError(f"navrl router did not start: {line!r}")

        def copy() -> None:  # the rest of its output, so the pipe never fills
            for rest in p.stdout:
                log.write(rest)

        self.copier = threading.Thread(target=copy, daemon=True)
        self.copier.start()

    def tail(self, name: str, chars: int = 2000) -> str:
        """The end of a process's log."""
        path = self.run / "logs" / f"{name}.log"
        return path.read_text(errors="replace")[-chars:] if path.is_file() else ""

    def dead(self) -> list[str]:
        """Processes other than the learner that exited."""
        return [n for n, p in self.procs.items() if n != "learner" and p.poll() is not None]

    def stop(self, timeout_s: float = 30.0) -> None:
        """SIGINT to every process still running, the router after the others; kill stragglers."""
        rest = [n for n in self.procs if n != "router"]
        for names in (rest, ["router"] if "router" in self else []):
            for name in names:
                if self.procs[name].poll() is None:
                    self.procs[name].send_signal(signal.SIGINT)
            for name in names:
                p = self.procs[name]
                try:
                    self.exit_codes[name] = p.wait(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
                    self.exit_codes[name] = "killed"
        if self.copier is not None:
            self.copier.join(timeout=timeout_s)  # the router's pipe is at its end
        for f in self.logs.values():
            f.close()

    def __contains__(self, name: str) -> bool:
        return name in self.procs
