"""Progress of child processes: the child's reports and the parent's board of lines.

A child process (one task family's, started by :func:`rl_service.runtime.parallel.run_per_task`)
tells its parent how far it is with :func:`report_progress` (items done of its total, and a
short note such as the success rate so far): one JSON line per report on a pipe of its own,
whose descriptor it finds in ``$NAVRL_PROGRESS_FD``. The parent keeps a
:class:`ProgressBoard` of the families and shows one line per family (items done / total,
rate, ETA): on a terminal a block of lines redrawn in place; otherwise (a log file, e.g.
under supervisord) plain lines every few seconds, for the families whose progress changed.
A child that sends no report shows the last line it wrote to stderr instead.

A single in-process loop (SFT's optimiser steps) shows its progress with a
:class:`StatusLine`: one line rewritten in place on a terminal, and elsewhere one plain line
per update (at most every few seconds), never a run of carriage returns in a log.

Call sequence, child side (a no-op where no parent listens)::

    for i in range(n):
        ...
        report_progress("vln", i + 1, n, "episodes", f"SR {sr:.3f}")

Offers:
    report_progress, PROGRESS_FD_ENV (child side); ProgressBoard, FamilyProgress, eta_s,
    format_duration, STATUS_EVERY_S (parent side); StatusLine, is_terminal (one loop's line).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TextIO

__all__ = [
    "PROGRESS_FD_ENV",
    "STATUS_EVERY_S",
    "FamilyProgress",
    "ProgressBoard",
    "StatusLine",
    "eta_s",
    "format_duration",
    "is_terminal",
    "report_progress",
]

PROGRESS_FD_ENV = "NAVRL_PROGRESS_FD"  # the write end of a child's progress pipe
STATUS_EVERY_S = 10.0  # s: default period of the plain status lines
REDRAW_EVERY_S = 0.5  # s: the live (terminal) display is redrawn at most this often


# ---------------------------------------------------------------------------- child side

_channel: int | None = None  # the progress pipe's write end, once opened
_channel_checked = False


def report_progress(task: str, done: int, total: int, unit: str = "", note: str = "") -> None:
    """Tell the parent (:func:`~rl_service.runtime.parallel.run_per_task`) how far this child is.

    A no-op in a process that no parent started (``$NAVRL_PROGRESS_FD`` unset). Never
    blocks: a report that does not fit the pipe (the parent not reading) is dropped, the
    next one carries the news; a closed pipe (the parent gone) ends the reports.

    Args:
        task: The task family.
        done: Items finished, counting those of an earlier run a resume skips.
        total: Items of the whole family.
        unit: What an item is, e.g. ``"episodes"``.
        note: A short extra shown after the ETA, e.g. ``"SR 0.417"``.
    """
    global _channel, _channel_checked
    if not _channel_checked:
        _channel_checked = True
        try:
            fd = int(os.environ[PROGRESS_FD_ENV])
            os.fstat(fd)
            os.set_blocking(fd, False)
            _channel = fd
        except (KeyError, ValueError, OSError):
            _channel = None
    if _channel is None:
        return
    msg = {"task": task, "done": int(done), "total": int(total), "unit": unit, "note": note}
    msg["t"] = time.monotonic()  # CLOCK_MONOTONIC: the parent's clock too (rate, not delivery)
    line = (json.dumps(msg)[:3000] + "\n").encode()  # < PIPE_BUF: written whole or not at all
    try:
        os.write(_channel, line)
    except BlockingIOError:
        pass
    except OSError:  # the parent closed its end
        _channel = None


# ---------------------------------------------------------------------------- parent side


def eta_s(first: tuple[float, int], last: tuple[float, int], total: int, now: float):
    """Seconds left to ``total`` items at the rate between two progress reports, or None.

    The rate is ``(done_last - done_first) / (t_last - t_first)``: items of this run only (a
    resumed family's first report already counts the items an earlier run did) and
    excluding the start-up before the first report. The ETA counts down from the last
    report: ``(total - done_last) / rate - (now - t_last)``, at least 0.

    Args:
        first: ``(time, done)`` of the first report (seconds, any clock).
        last: ``(time, done)`` of the latest report.
        total: Items in all.
        now: The current time on the same clock.

    Returns:
        Seconds, or None while no item has finished since the first report.
    """
    (t0, d0), (t1, d1) = first, last
    if d1 <= d0 or t1 <= t0:
        return None
    rate = (d1 - d0) / (t1 - t0)
    return max(0.0, (total - d1) / rate - (now - t1))


def format_duration(seconds: float) -> str:
    """``1h02m``, ``4m05s`` or ``12s``."""
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    return f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"


def _rate(per_s: float, unit: str) -> str:
    """``3.2 episodes/s`` or, under one a second, ``12.5 episodes/min``."""
    unit = f" {unit}" if unit else ""
    return f"{per_s:.1f}{unit}/s" if per_s >= 1 else f"{60 * per_s:.1f}{unit}/min"


@dataclass
class FamilyProgress:
    """What the parent knows of one family's subprocess (times on ``time.monotonic``)."""

    task: str
    state: str = "waiting"  # waiting | running | done | failed
    pid: int | None = None
    started: float | None = None  # the subprocess's start
    ended: float | None = None
    returncode: int | None = None
    done: int = 0
    total: int | None = None
    unit: str = ""
    note: str = ""
    first: tuple[float, int] | None = None  # (time, done) of the first report
    last: tuple[float, int] | None = None  # (time, done) of the latest report
    fallback: str = ""  # the last stderr line, while no report came

    def update(self, msg: dict, now: float) -> None:
        """Take one report of :func:`report_progress` (timed by its ``t``, else ``now``).

        A report carries the time it was made, so reports read together (the parent reads
        every tenth of a second) still give the rate at which the items finished.
        """
        now = min(now, float(msg.get("t", now)))  # never ahead of the parent's clock
        self.done, self.total = int(msg["done"]), int(msg["total"])
        self.unit, self.note = str(msg.get("unit", "")), str(msg.get("note", ""))
        if self.first is None:
            self.first = (now, self.done)
        self.last = (now, self.done)

    def eta(self, now: float) -> float | None:
        """Seconds left (:func:`eta_s`), or None before a rate is known."""
        if self.first is None or self.last is None or self.total is None:
            return None
        return eta_s(self.first, self.last, self.total, now)

    def line(self, what: str, now: float) -> str:
        """``<what> <task>: 12/50 episodes, 3.4 episodes/min, ETA 11m10s, elapsed 3m30s, SR 0.4``.

        Or ``waiting``, ``running (pid, elapsed)`` before a report, ``done, 50/50 episodes
        in 14m02s`` or ``failed (exit 2) after 3s``.
        """
        head = f"{what} {self.task}:"
        if self.state == "waiting":
            return f"{head} waiting"
        t0 = self.started if self.started is not None else now
        took = format_duration((self.ended if self.ended is not None else now) - t0)
        if self.state == "failed":
            return f"{head} failed (exit {self.returncode}) after {took}"
        unit = f" {self.unit}" if self.unit else ""
        note = f", {self.note}" if self.note else ""
        if self.state == "done":
            if self.total is None:  # no report: nothing more to say
                return f"{head} done"
            return f"{head} done, {self.done}/{self.total}{unit} in {took}{note}"
        if self.total is None:  # no report yet
            extra = f": {self.fallback}" if self.fallback else ""
            return f"{head} running (pid {self.pid}, {took}){extra}"
        parts = [f"{self.done}/{self.total}{unit}"]
        assert self.first is not None and self.last is not None
        (ta, da), (tb, db) = self.first, self.last
        if db > da and tb > ta:
            parts.append(_rate((db - da) / (tb - ta), self.unit))
        eta = self.eta(now)
        parts.append(f"ETA {format_duration(eta)}" if eta is not None else "ETA ?")
        return f"{head} " + ", ".join(parts) + f", elapsed {took}{note}"


class ProgressBoard:
    """One line per task family: a block redrawn in place on a terminal, plain lines elsewhere.

    Call sequence: ``started(task, pid)``, then ``report(task, msg)`` per progress message,
    ``ended(task, returncode)``, with ``tick()`` in the wait loop and ``close()`` at the end.

    Args:
        tasks: The families, in display order.
        what: The stage, first word of each line (``"collect"``).
        stream: Where lines go (default: ``sys.stderr`` at construction).
        live: Redraw a block in place (ANSI cursor moves); default: whether ``stream`` is a
            terminal.
        status_every_s: Plain mode: at most this often (seconds), a line per running family
            whose progress changed since its last line. Live mode: ignored (redrawn every
            half second).
        clock: ``time.monotonic``; a test passes its own.
    """

    def __init__(
        self,
        tasks: Sequence[str],
        what: str,
        stream: TextIO | None = None,
        live: bool | None = None,
        status_every_s: float = STATUS_EVERY_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.stream = sys.stderr if stream is None else stream
        live = is_terminal(self.stream) if live is None else live
        self.live, self.what, self.every, self.clock = live, what, status_every_s, clock
        self.families = {t: FamilyProgress(t) for t in tasks}
        self._drawn = 0  # lines of the live block on screen
        self._last_draw = -math.inf
        self._last_status = clock()
        self._shown: dict[str, tuple] = {}  # plain mode: what each family's last line said

    def started(self, task: str, pid: int) -> None:
        """A family's subprocess started."""
        fam = self.families[task]
        fam.state, fam.pid, fam.started = "running", pid, self.clock()
        if self.live:
            self._draw(force=True)
        else:
            self._print(f"{self.what} {task}: started (pid {pid})")

    def report(self, task: str, msg: dict) -> None:
        """A progress message of a family's subprocess (see :func:`report_progress`)."""
        self.families[task].update(msg, self.clock())

    def fallback(self, task: str, line: str) -> None:
        """The last stderr line of a family that sends no reports."""
        self.families[task].fallback = line

    def ended(self, task: str, returncode: int) -> None:
        """A family's subprocess exited."""
        fam = self.families[task]
        fam.state = "failed" if returncode else "done"
        fam.returncode, fam.ended = returncode, self.clock()
        if self.live:
            self._draw(force=True)
            return
        if not returncode and fam.total is None and self.every < math.inf:
            self._print_changed(fam, fam.ended)  # a family without reports: its last word
        self._print(fam.line(self.what, fam.ended))

    def tick(self) -> None:
        """Redraw (live) or print the due status lines (plain); call it in the wait loop."""
        now = self.clock()
        if self.live:
            self._draw()
            return
        if now - self._last_status < self.every:
            return
        self._last_status = now
        for fam in self.families.values():
            if fam.state == "running":
                self._print_changed(fam, now)

    def _print_changed(self, fam: FamilyProgress, now: float) -> None:
        """Plain mode: print the family's line if it says something new.

        A family that sends no reports has its raw last stderr line printed instead.
        """
        if fam.total is None:
            key, text = ("stderr", fam.fallback), fam.fallback
        else:
            key, text = (fam.done, fam.total, fam.note), fam.line(self.what, now)
        if text and self._shown.get(fam.task) != key:
            self._shown[fam.task] = key
            self._print(text)

    def lines(self) -> list[str]:
        """The current line of every family, in order."""
        now = self.clock()
        return [fam.line(self.what, now) for fam in self.families.values()]

    def close(self) -> None:
        """Leave the final block on screen (live mode)."""
        if self.live:
            self._draw(force=True)

    def _draw(self, force: bool = False) -> None:
        now = self.clock()
        if not force and now - self._last_draw < REDRAW_EVERY_S:
            return
        self._last_draw = now
        width = max(20, _columns(self.stream) - 1)  # no wrap: the block keeps its height
        out = [f"\x1b[{self._drawn}F"] if self._drawn else []  # up to the block's first line
        out += [f"\x1b[2K{line[:width]}\n" for line in self.lines()]
        self._drawn = len(self.families)
        self.stream.write("".join(out))
        self.stream.flush()

    def _print(self, line: str) -> None:
        print(line, file=self.stream, flush=True)


def is_terminal(stream: TextIO) -> bool:
    """Whether ``stream`` is a terminal that takes cursor moves (a tty, ``$TERM`` not dumb)."""
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty()) and os.environ.get("TERM") != "dumb"


class StatusLine:
    """The progress line of one loop: rewritten in place on a terminal, plain lines elsewhere.

    Call sequence: ``update(text)`` as often as the loop likes, ``close()`` at the end. On a
    terminal each update redraws the line (a carriage return, then the text padded over a
    longer previous one) and ``close()`` ends it with a newline. Elsewhere (a pipe, a log
    file) an update prints its text as one line when ``every_s`` seconds have passed since
    the last line printed (the first update always prints), and ``close()`` prints the last
    text if it was held back: a log gets a line every few seconds and the final state.

    Args:
        stream: Where the line goes (default: ``sys.stderr`` at construction).
        live: Rewrite in place; default: :func:`is_terminal` of ``stream``.
        every_s: Plain mode: seconds between printed lines.
        clock: ``time.monotonic``; a test passes its own.
    """

    def __init__(
        self,
        stream: TextIO | None = None,
        live: bool | None = None,
        every_s: float = STATUS_EVERY_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.live = is_terminal(self.stream) if live is None else live
        self.every, self.clock = every_s, clock
        self._width = 0  # live: the longest line drawn, padded over
        self._last_print = -math.inf
        self._pending: str | None = None  # plain: the newest text not printed yet

    def update(self, text: str) -> None:
        """Show ``text`` as the loop's current state."""
        if self.live:
            self._width = max(self._width, len(text))
            self.stream.write(f"\r{text.ljust(self._width)}")
            self.stream.flush()
            return
        now = self.clock()
        if now - self._last_print >= self.every:
            self._last_print, self._pending = now, None
            print(text, file=self.stream, flush=True)
        else:
            self._pending = text

    def close(self) -> None:
        """End the line (live) or print the last update if it was held back (plain)."""
        if self.live:
            if self._width:
                print(file=self.stream, flush=True)
        elif self._pending is not None:
            print(self._pending, file=self.stream, flush=True)
        self._width, self._pending = 0, None


def _columns(stream) -> int:
    """The width of the terminal ``stream`` writes to (stdout may go elsewhere)."""
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, OSError, ValueError):
        return shutil.get_terminal_size().columns
