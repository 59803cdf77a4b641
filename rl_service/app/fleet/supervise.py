"""supervisord's restart rules for programs that run elsewhere (the Ray launcher's supervisor).

:class:`Supervision` keeps one :class:`ProgramRecord` per program and, at each
:meth:`Supervision.tick`, polls them through a :class:`Runner` and acts as supervisord would
with the same settings (``fleet.startsecs``, ``fleet.startretries``, each program's
``autorestart`` and own ``startsecs``):

- a started program is STARTING; once it has run ``startsecs`` it is RUNNING and its count of
  failed starts goes back to 0;
- one that exits while STARTING failed to start: BACKOFF, started again after as many
  seconds as it has failed starts in a row, and FATAL (never started again) once it has failed
  ``startretries + 1`` times in a row;
- one that exits while RUNNING is EXITED; it is started again at once with ``autorestart``
  ``true``, or ``unexpected`` and an exit status other than 0 (a learner done with its
  iterations exits 0 and stays EXITED);
- a program whose process is lost (its Ray actor died) exited with status ``None``: a crash.

Call sequence::

    sup = Supervision(programs, runner, startsecs=10, startretries=3)
    sup.start()               # every program, in priority order
    while running: sup.tick()  # poll, restart; sup.rows() is the status table
    sup.stop()                # SIGINT in reverse priority order, then wait for each

No Ray and no torch here: the unit tests drive it with a fake runner and clock.

Offers:
    Supervision, ProgramRecord, Runner, STATES.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

__all__ = ["STATES", "ProgramRecord", "Runner", "Supervision"]

# supervisord's process states that a program of this supervisor can be in
STATES = ("STOPPED", "STARTING", "RUNNING", "BACKOFF", "EXITED", "FATAL", "STOPPING")
LOST = None  # the exit status of a program whose process (or its actor) was lost


class Runner(Protocol):
    """Starts, polls and stops the process of a program (a Ray actor, or a fake)."""

    def spawn(self, program: Any) -> Any:
        """Start ``program`` (a :class:`rl_service.app.fleet.programs.Program`); a handle."""
        ...

    def poll(self, handle: Any) -> tuple[bool, int | None]:
        """``(exited, status)``: status is the exit status, ``None`` when the process was lost."""
        ...

    def where(self, handle: Any) -> tuple[str, int | None, str]:
        """``(node, pid, actor)`` of the running process ("", None, "" when unknown)."""
        ...

    def stop(self, handles: Sequence[Any], timeout_s: float) -> list[int | None]:
        """SIGINT each process, SIGKILL those still running after ``timeout_s``, end handles.

        Returns their exit statuses (None: lost).
        """
        ...


@dataclass
class ProgramRecord:
    """What the supervisor knows of one program; a row of ``navrl status``."""

    name: str
    role: str
    state: str = "STOPPED"
    node: str = ""
    pid: int | None = None
    actor: str = ""  # the name of the Ray actor running it ("" for none)
    restarts: int = 0  # count: starts after the first
    failed_starts: int = 0  # count: exits within startsecs in a row
    exit_status: int | None = None  # of its last exit (None: lost, or not exited yet)
    started_at: float = 0.0  # s: monotonic time of its last start
    retry_at: float = 0.0  # s: monotonic time of its next start (BACKOFF)
    said: str = ""  # what happened last, in words


class Supervision:
    """supervisord's state machine over ``programs``, run through ``runner``.

    Args:
        programs: The fleet's programs (name, argv, priority, autorestart, role, startsecs).
        runner: Starts, polls and stops their processes.
        startsecs: s a program must run to count as started (a program's own ``startsecs``
            wins).
        startretries: Failed starts in a row after the first before a program is FATAL.
        clock: Monotonic seconds (a fake clock in tests).
    """

    def __init__(
        self,
        programs: Sequence[Any],
        runner: Runner,
        startsecs: float,
        startretries: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.programs = sorted(programs, key=lambda p: p.priority)
        self.runner, self.startsecs, self.startretries = runner, startsecs, startretries
        self.clock = clock
        self.records = {p.name: ProgramRecord(p.name, p.role) for p in self.programs}
        self.handles: dict[str, Any] = {}
        self.stopping = False

    def start(self) -> None:
        """Start every program, in priority order."""
        for p in self.programs:
            self._spawn(p, first=True)

    def _startsecs(self, program: Any) -> float:
        return self.startsecs if program.startsecs is None else program.startsecs

    def _spawn(self, program: Any, first: bool = False) -> None:
        rec = self.records[program.name]
        rec.started_at = self.clock()
        rec.restarts += 0 if first else 1
        try:
            handle = self.runner.spawn(program)
        except Exception as exc:  # no node has its resources, a bad argv, ...: a failed start
            rec.node, rec.pid, rec.actor = "", None, ""
            self._failed_start(program, f"could not start: {exc}")
            return
        self.handles[program.name] = handle
        rec.node, rec.pid, rec.actor = self.runner.where(handle)
        rec.state = "STARTING"
        rec.said = "started" if first else f"restarted ({rec.said})" if rec.said else "restarted"

    def _failed_start(self, program: Any, why: str) -> None:
        rec = self.records[program.name]
        rec.failed_starts += 1
        if rec.failed_starts > self.startretries:
            rec.state = "FATAL"
            rec.said = (
                f"{why}; it failed to start (exited within startsecs "
                f"{self._startsecs(program):g} s) {rec.failed_starts} times in a row: FATAL"
            )
            return
        rec.state, rec.retry_at = "BACKOFF", self.clock() + rec.failed_starts
        rec.said = f"{why}; failed start {rec.failed_starts}, retried in {rec.failed_starts} s"

    def tick(self) -> None:
        """Poll every program once and act on what changed (restarts, FATAL)."""
        if self.stopping:
            return
        now = self.clock()
        for p in self.programs:
            rec = self.records[p.name]
            if rec.state == "BACKOFF" and now >= rec.retry_at:
                self._spawn(p)
                continue
            if rec.state not in ("STARTING", "RUNNING"):
                continue
            exited, status = self.runner.poll(self.handles[p.name])
            up_for = now - rec.started_at
            if not exited:
                if rec.state == "STARTING" and up_for >= self._startsecs(p):
                    rec.state, rec.failed_starts = "RUNNING", 0
                    rec.said = f"running (outlasted startsecs {self._startsecs(p):g} s)"
                continue
            self.handles.pop(p.name)
            rec.exit_status, rec.pid = status, None
            how = "lost (its actor died)" if status is LOST else f"exit status {status}"
            if rec.state == "STARTING":
                self._failed_start(p, f"exited after {up_for:.1f} s ({how})")
                continue
            expected = status == 0
            rec.state, rec.said = "EXITED", f"exited ({how}; {'' if expected else 'not '}expected)"
            if p.autorestart == "true" or (p.autorestart == "unexpected" and not expected):
                self._spawn(p)
                rec.said = f"restarted after it {'exited' if expected else 'crashed'} ({how})"

    def stop(self, timeout_s: float) -> None:
        """Stop every running program: reverse priority order, SIGINT, then SIGKILL."""
        self.stopping = True
        by_priority: dict[int, list[Any]] = {}
        for p in reversed(self.programs):
            by_priority.setdefault(p.priority, []).append(p)
        for group in by_priority.values():  # the learner first, the router last
            running = [p for p in group if p.name in self.handles]
            if not running:
                continue
            for p in running:
                self.records[p.name].state = "STOPPING"
            statuses = self.runner.stop([self.handles.pop(p.name) for p in running], timeout_s)
            for p, status in zip(running, statuses, strict=True):
                rec = self.records[p.name]
                rec.state, rec.pid, rec.exit_status = "STOPPED", None, status
                rec.said = f"stopped (exit status {status})"
        for rec in self.records.values():
            if rec.state in ("BACKOFF", "STARTING"):
                rec.state = "STOPPED"

    def rows(self) -> list[dict]:
        """Each program's record as a dict, in priority order (the status table)."""
        return [asdict(self.records[p.name]) for p in self.programs]

    def done(self, name: str) -> bool:
        """Whether program ``name`` is over: EXITED and not restarted, or FATAL."""
        return self.records[name].state in ("EXITED", "FATAL")
