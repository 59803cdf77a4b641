"""What a bench reads of a running process from ``/proc``: memory, open files, threads, CPU.

Offers:
    proc_sample, proc_cpu_s, ols_slope.
"""

from __future__ import annotations

import math
import os

__all__ = ["ols_slope", "proc_cpu_s", "proc_sample"]


def proc_sample(pid: int) -> dict[str, float] | None:
    """``rss_mb``, ``fds`` and ``threads`` of process ``pid``; None if it is gone.

    Linux only (``/proc/<pid>/status`` and ``/proc/<pid>/fd``).
    """
    try:
        with open(f"/proc/{pid}/status") as f:
            status = dict(line.split(":", 1) for line in f if ":" in line)
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    if status.get("State", "").strip().startswith("Z"):  # exited, not reaped yet
        return None
    rss_kb = float(status.get("VmRSS", "0 kB").split()[0])
    return {"rss_mb": rss_kb / 1024.0, "fds": float(fds), "threads": float(status["Threads"])}


def proc_cpu_s(pid: int) -> float | None:
    """CPU seconds process ``pid`` has used so far (user + system, all its threads); None if gone.

    ``utime`` and ``stime`` of ``/proc/<pid>/stat`` (fields 14 and 15, in clock ticks; read
    after the last ``)``, since the command name in between may hold spaces or parentheses).
    Linux only.
    """
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    fields = stat.rsplit(")", 1)[1].split()  # from field 3 (state) on
    if fields[0] == "Z":  # exited, not reaped yet
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def ols_slope(ts: list[float], ys: list[float]) -> tuple[float, float] | None:
    """The least-squares slope of ``ys`` on ``ts`` and its standard error; None under 3 points.

    ``slope = sum((t - t_mean)(y - y_mean)) / sum((t - t_mean)^2)``, ``se = sqrt(s^2 / Sxx)``
    with ``s^2`` the residual variance on ``n - 2`` degrees of freedom.
    """
    n = len(ts)
    if n < 3 or n != len(ys):
        return None
    tm, ym = sum(ts) / n, sum(ys) / n
    sxx = sum((t - tm) ** 2 for t in ts)
    if sxx <= 0:
        return None
    slope = sum((t - tm) * (y - ym) for t, y in zip(ts, ys, strict=True)) / sxx
    resid = [y - ym - slope * (t - tm) for t, y in zip(ts, ys, strict=True)]
    s2 = sum(r * r for r in resid) / (n - 2)
    return slope, math.sqrt(s2 / sxx)
