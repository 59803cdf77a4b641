"""CPU seconds of a bench arm's process groups and of the whole machine, read from ``/proc``.

``navrl bench learn`` samples, about once a second, the CPU time (user + system) each
process of an arm's fleet has used, with the processes they started, grouped by role
(``learner``, ``workers``, ``server``, ``router``), and the machine's busy CPU time from
``/proc/stat`` (every process on it, the arm's and other jobs'). :class:`CpuMeter` keeps
the last value read for each process, so a process that has exited keeps what it used up
to its last sample. The arm's report has the differences between two samples: the one at
which the learner's first iteration was written and the one at which its last was, so
start-up and shutdown are left out.

What it tells: cores used by each group over the window (CPU seconds over wall seconds),
CPU seconds per iteration, and how many of the machine's cores were busy. When the arm's
groups together use about the cores the machine has left beside other jobs, the work is
CPU-bound, and overlapping rollouts with updates cannot make an iteration shorter.

Linux only (``/proc``); elsewhere every reading is None.

Offers:
    CpuMeter, process_cpu_s, machine_cpu_s, group_of.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

__all__ = ["CpuMeter", "group_of", "machine_cpu_s", "process_cpu_s"]

_PROC = Path("/proc")
_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100  # ticks per second


def _stat_fields(pid: int) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name, or None (gone, not Linux)."""
    try:
        text = (_PROC / str(pid) / "stat").read_text()
    except OSError:
        return None
    return text[text.rindex(")") + 2 :].split()  # the name may hold spaces and parentheses


def process_cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system, all its threads) of ``pid`` itself, or None if gone.

    Fields 14 and 15 of ``proc(5)``'s stat (clock ticks). Not the children it waited for
    (16, 17): :class:`CpuMeter` reads each descendant itself, and would count them twice.
    """
    f = _stat_fields(pid)
    if f is None:
        return None
    return (int(f[11]) + int(f[12])) / _TICK  # fields 14, 15 (counted from 1 with the pid)


def _children() -> dict[int, list[int]]:
    """``ppid -> pids`` of every process now running."""
    out: dict[int, list[int]] = {}
    for d in _PROC.iterdir() if _PROC.is_dir() else ():
        if d.name.isdigit():
            f = _stat_fields(int(d.name))
            if f is not None:
                out.setdefault(int(f[1]), []).append(int(d.name))
    return out


def machine_cpu_s() -> tuple[float, float] | None:
    """``(busy, total)`` CPU seconds of the machine since boot, summed over its cores.

    Busy is user + nice + system + irq + softirq + steal of ``/proc/stat``'s ``cpu`` line;
    total adds idle and iowait.
    """
    try:
        first = (_PROC / "stat").read_text().split("\n", 1)[0].split()
    except OSError:
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = (int(x) for x in first[1:9])
    busy = user + nice + system + irq + softirq + steal
    return busy / _TICK, (busy + idle + iowait) / _TICK


def group_of(name: str) -> str:
    """The group of a fleet process by its name.

    ``worker3`` -> ``workers``, ``infer0`` -> ``server``; ``learner`` and ``router`` are
    their own.
    """
    if name.startswith("worker"):
        return "workers"
    if name.startswith("infer"):
        return "server"
    return name


class CpuMeter:
    """Samples of the CPU seconds used by named processes (with descendants), and marks.

    Call :meth:`sample` with ``name -> pid`` as often as wanted; :meth:`mark` keeps the
    current totals under a label; :meth:`between` gives the differences of two marks.
    :meth:`tick` and :meth:`window` do this for the iterations of one learner.
    """

    def __init__(self) -> None:
        self._last: dict[int, float] = {}  # pid -> last CPU s read (kept after it exits)
        self._owner: dict[int, str] = {}  # pid -> group
        self._machine: tuple[float, float] | None = None
        self._marks: dict[str, tuple[float, dict[str, float], tuple[float, float] | None]] = {}
        self._rows: dict[str, int] = {}  # iterations written at the marks of :meth:`tick`

    def sample(self, pids: dict[str, int]) -> None:
        """Read every process of ``pids`` and its descendants now running."""
        kids = _children()
        for name, root in pids.items():
            todo = [root]
            while todo:
                pid = todo.pop()
                self._owner.setdefault(pid, group_of(name))
                todo.extend(kids.get(pid, []))
                s = process_cpu_s(pid)
                if s is not None:
                    self._last[pid] = s
        self._machine = machine_cpu_s()

    def totals(self) -> dict[str, float]:
        """CPU seconds per group, as of the last sample."""
        out: dict[str, float] = {}
        for pid, s in self._last.items():
            g = self._owner[pid]
            out[g] = out.get(g, 0.0) + s
        return out

    def mark(self, label: str, t: float) -> None:
        """Keep the last sample's totals under ``label``, taken at monotonic ``t`` (s)."""
        self._marks[label] = (t, self.totals(), self._machine)

    def tick(self, pids: dict[str, int], rows: int, t: float) -> None:
        """Sample ``pids``; mark the first and the last iteration written.

        ``first`` is marked when ``rows`` (iterations written) is first above 0, ``last``
        whenever it grows; :meth:`window` is between the two.
        """
        self.sample(pids)
        if rows and "first" not in self._marks:
            self.mark("first", t)
            self._rows["first"] = rows
        if rows > self._rows.get("last", 0):
            self.mark("last", t)
            self._rows["last"] = rows

    def window(self) -> dict[str, Any] | None:
        """:meth:`between` the first and the last iteration seen by :meth:`tick`."""
        n = self._rows.get("last", 0) - self._rows.get("first", 0)
        return self.between("first", "last", n)

    def between(self, a: str, b: str, iterations: int) -> dict[str, Any] | None:
        """The window from mark ``a`` to mark ``b`` over which ``iterations`` were written.

        Returns wall seconds, CPU seconds and cores used per group and in all (``arm``),
        CPU seconds per iteration per group, and the machine's busy cores (every process)
        with the cores it has; None if a mark is missing or the window is empty.
        """
        if a not in self._marks or b not in self._marks:
            return None
        (t0, c0, m0), (t1, c1, m1) = self._marks[a], self._marks[b]
        wall = t1 - t0
        if wall <= 0 or iterations <= 0:
            return None
        cpu = {g: c1.get(g, 0.0) - c0.get(g, 0.0) for g in sorted(set(c0) | set(c1))}
        cpu["arm"] = sum(cpu.values())
        out: dict[str, Any] = {
            "window_s": wall,
            "window_iterations": iterations,
            "cpu_s": cpu,
            "cores": {g: s / wall for g, s in cpu.items()},
            "cpu_s_per_iteration": {g: s / iterations for g, s in cpu.items()},
            "machine_cores": os.cpu_count(),
        }
        if m0 is not None and m1 is not None and m1[1] > m0[1]:
            busy = (m1[0] - m0[0]) / (m1[1] - m0[1])  # fraction of the machine's CPU time
            out["machine_busy_cores"] = busy * (os.cpu_count() or 1)
            out["other_busy_cores"] = out["machine_busy_cores"] - out["cores"]["arm"]
        return out
