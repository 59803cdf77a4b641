"""``navrl bench soak``: a real fleet running GRPO for a while, its resources sampled over time.

The fleet of :mod:`rl_service.app.bench.fleetrun` (a router, an inference server, 2
simulator workers and the learner, tiny preset, probe simulator) runs GRPO for
``--minutes``, counted from the learner's first iteration (the start-up is left out). Every
``every_s`` seconds (default :data:`EVERY_S`) the bench samples each
process's RSS, open file descriptors and threads (``/proc``) and, from its status record,
the frame cache (``cached_episodes``), the replay guard (``replay_guard_entries``) and the
membership tables (``membership_entries``). The learner has two iteration times:
``iteration_s``, the wall time from ``metrics.jsonl`` (``rollout_s + update_s`` of each
iteration, timed by the first sample that sees it; the first iteration, which holds the
start-up, is left out), and ``iteration_cpu_s``, the learner process's CPU seconds (user +
system, all threads: ``/proc/<pid>/stat``) between two samples over the iterations completed
between them (:class:`CpuPerIteration`). Every other process has the same figure,
``cpu_s_per_iteration`` (its CPU seconds over the learner's iterations completed between
two samples), so a learner whose own work grows can be told from a slower machine or a
fleet whose work grew: wall time grows when other jobs load the machine; CPU time per
iteration also grows a little under contention (caches, polling that runs longer), and then
in every process alike. The learner's ``cpu_ms_per_decision`` is its CPU milliseconds over
the decisions collected in those iterations (``decisions`` of ``metrics.jsonl``): a policy
whose episodes get longer makes each iteration more work, not each decision.

The report has, per process and metric, the samples' count, first, last and mean, the
least-squares slope per hour with its standard error, the same fit over the second half of
the samples (``second_half_slope_per_h``, ``second_half_se_per_h``: the start-up's
allocation, which a short run's full fit mixes in, left out), the growth the full slope
projects over a week (168 h), and ``grows_in_a_week``: the slope is more than 2 SE above 0
and a week of it would add more than :data:`WEEK_LIMIT` of the metric (a share of its mean,
or an absolute floor for metrics near 0), and so is the second half's (where it has 3 points
or more), and the slope of :data:`BLOCKS` block means (``block_slope_per_h``,
``block_se_per_h``: :func:`block_slope`, where there are 2 points a block or more) is also
more than 2 of its SEs above 0: samples 20 s apart wander together (lag-1 autocorrelation
0.47 in the learner's CPU per iteration over an hour), which the all-points SE does not
see. The second condition keeps a warm-up that levels off from being flagged: a
process's RSS climbs for its first minutes (the heap reaching its working size: allocator
caches, fragmentation of glibc's heap under tensors of varying shapes) and then stays, which
an hour's full fit still reads as a slope; a leak grows in both halves. ``series`` has the
samples themselves (``[seconds, value]`` per process and metric), so any window can be
refitted. A short run's slopes are noise (the start-up's allocation dominates); the figures
that count are those of an hour or more.

The sampling itself is :class:`Sampler`, which ``navrl bench chaos`` also runs over its own
fleet (``sample_every_s``), so the default tests check both benches on one fleet.

Offers:
    run, slopes, Sampler, CpuPerIteration, EVERY_S, WEEK_LIMIT.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

from rl_service.app.bench.fleetrun import (
    MetricsTail,
    StatusTap,
    metrics_rows,
    set_up,
    wait_first_iteration,
)
from rl_service.app.bench.procstat import ols_slope, proc_cpu_s, proc_sample

__all__ = ["EVERY_S", "WEEK_LIMIT", "CpuPerIteration", "Sampler", "run", "slopes"]

EVERY_S = 20.0  # seconds between samples
WEEK_H = 168.0
WEEK_LIMIT = {  # metric: (share of its mean, absolute floor) a week may add before it matters
    "rss_mb": (0.5, 64.0),
    "fds": (0.5, 32.0),
    "threads": (0.5, 16.0),
    "cached_episodes": (1.0, 64.0),
    "replay_guard_entries": (1.0, 64.0),
    "membership_entries": (1.0, 16.0),
    "iteration_s": (0.5, 1.0),
    "iteration_cpu_s": (0.5, 1.0),
    "cpu_s_per_iteration": (0.5, 1.0),
    "cpu_ms_per_decision": (0.5, 1.0),
}
BLOCKS = 15  # block means the robust fit uses (4-minute blocks in an hour; see block_slope)
STATUS_METRICS = ("cached_episodes", "replay_guard_entries", "membership_entries")
PROCESSES = ("router", "infer0", "worker0", "worker1", "learner")


def slopes(series: dict[str, dict[str, list[tuple[float, float]]]]) -> dict[str, Any]:
    """Per process and metric: the OLS slope per hour, its SE and the week's flag.

    Args:
        series: ``process -> metric -> [(seconds since start, value), ...]``.
    """
    out: dict[str, Any] = {}
    for proc, metrics in series.items():
        out[proc] = {}
        for metric, points in metrics.items():
            ts, ys = [t / 3600.0 for t, _ in points], [y for _, y in points]
            row: dict[str, Any] = {"n": len(points)}
            if ys:
                row.update(first=ys[0], last=ys[-1], mean=sum(ys) / len(ys))
            fit = ols_slope(ts, ys)
            late = ols_slope(*_second_half(ts, ys)) if ts else None
            block = block_slope(ts, ys)
            if late is not None:
                row.update(second_half_slope_per_h=late[0], second_half_se_per_h=late[1])
            if block is not None:
                row.update(block_slope_per_h=block[0], block_se_per_h=block[1])
            if fit is not None:
                slope, se = fit
                share, floor = WEEK_LIMIT.get(metric, (0.5, 1.0))
                limit, week = max(share * abs(row["mean"]), floor), slope * WEEK_H
                grows = slope > 2 * se and week > limit
                if late is not None:  # a warm-up that levels off (caches, the heap) is no growth
                    grows = grows and late[0] > 2 * late[1] and late[0] * WEEK_H > limit
                if block is not None:  # samples that wander together are not independent
                    grows = grows and block[0] > 2 * block[1]
                row.update(slope_per_h=slope, se_per_h=se, week_growth=week, grows_in_a_week=grows)
            out[proc][metric] = row
    return out


def block_slope(
    ts: list[float], ys: list[float], blocks: int = BLOCKS
) -> tuple[float, float] | None:
    """The slope and SE of the means of ``blocks`` runs of consecutive points; None if short.

    Samples a few seconds apart are not independent (a series wanders: the learner's time
    per iteration follows what the policy does, the machine's other work), so the OLS SE of
    all points is too small. The points are cut into ``blocks`` runs of (nearly) equal
    length in time order, and the block means are fitted on the block mean times
    (:func:`~rl_service.app.bench.procstat.ols_slope`): an SE that holds while the wander is
    shorter than a block. None with fewer than 2 points per block.
    """
    n = len(ts)
    if n < 2 * blocks or n != len(ys):
        return None
    cuts = [round(k * n / blocks) for k in range(blocks + 1)]
    tb = [sum(ts[a:b]) / (b - a) for a, b in zip(cuts, cuts[1:], strict=False)]
    yb = [sum(ys[a:b]) / (b - a) for a, b in zip(cuts, cuts[1:], strict=False)]
    return ols_slope(tb, yb)


def _second_half(ts: list[float], ys: list[float]) -> tuple[list[float], list[float]]:
    """The points at or after the middle of the series' time span."""
    mid = (ts[0] + ts[-1]) / 2
    keep = [k for k, t in enumerate(ts) if t >= mid]
    return [ts[k] for k in keep], [ys[k] for k in keep]


def _cpu_key(process: str) -> str:
    """The series of a process's CPU seconds per iteration: the learner's is its own."""
    return "iteration_cpu_s" if process == "learner" else "cpu_s_per_iteration"


class CpuPerIteration:
    """A process's CPU seconds per iteration, between samples that saw iterations complete.

    :meth:`add` takes each sample's pid, CPU seconds so far and iterations written so far
    (rows of ``metrics.jsonl``). Between two samples that saw the count rise, the point is
    the CPU seconds used over the iterations completed. A new pid (a restarted learner: its
    CPU count starts over, and its first iteration holds its start-up) or fewer rows (a
    resume trimmed them) starts over: the first sample that then sees a new iteration is the
    next mark, so a process's start-up is never in a point. The count may be any total that
    grows with the run: the learner's decisions collected give its CPU per decision.
    """

    def __init__(self) -> None:
        self._pid: int | None = None
        self._cpu: float | None = None  # CPU seconds at the mark; None: no mark yet
        self._rows = 0  # iterations written at the mark

    def add(self, pid: int, cpu_s: float | None, rows: float) -> float | None:
        """One sample; returns CPU seconds per iteration since the mark (None: no point)."""
        if cpu_s is None:  # the process is gone: its successor starts over
            self._pid = None
            return None
        if pid != self._pid or rows < self._rows:
            self._pid, self._cpu, self._rows = pid, None, rows
            return None
        if rows == self._rows:  # no iteration completed: the mark stays where it is
            return None
        point = None if self._cpu is None else (cpu_s - self._cpu) / (rows - self._rows)
        self._cpu, self._rows = cpu_s, rows
        return point


class Sampler:
    """The soak's samples of a running fleet: ``/proc`` figures, status metrics, iterations.

    Args:
        fleet: The :class:`~rl_service.app.fleet.local.LocalFleet` (each name's current
            process is sampled: a restarted one under its new pid).
        tap: The fleet's :class:`~rl_service.app.bench.fleetrun.StatusTap`.
        run: The learner's run folder (``metrics.jsonl``).
        processes: The process names to sample.
    """

    def __init__(self, fleet, tap, run: Path, processes) -> None:
        self.fleet, self.tap, self.run, self.processes = fleet, tap, run, tuple(processes)
        self.series: dict[str, dict[str, list]] = {p: {} for p in self.processes}
        self.samples = 0
        self._tail = MetricsTail(run, ("decisions",))  # each row read once: flat work
        self._its: list[tuple[float, float]] = []  # (sample time, iteration wall s)
        self._meters = {p: CpuPerIteration() for p in self.processes}  # CPU s per iteration
        self._per_decision = CpuPerIteration()  # the learner's CPU s per decision collected

    def sample(self, now: float) -> None:
        """One sample of every process, ``now`` seconds since the clock started."""
        new = self._tail.read()
        rows = self._tail.count
        self.samples += 1
        for name in self.processes:
            pid = self.fleet.procs[name].pid
            s = proc_sample(pid)
            for k, v in (s or {}).items():
                self.series[name].setdefault(k, []).append((now, v))
            cpu = proc_cpu_s(pid)
            per_it = self._meters[name].add(pid, cpu, rows)
            if per_it is not None:
                self.series[name].setdefault(_cpu_key(name), []).append((now, per_it))
            if name == "learner":  # its work per unit: iterations may grow in decisions
                decided = self._tail.totals["decisions"]
                per_dec = self._per_decision.add(pid, cpu, decided)
                if per_dec is not None:
                    self.series[name].setdefault("cpu_ms_per_decision", []).append(
                        (now, 1000.0 * per_dec)
                    )
            m = self.tap.get(name if name != "learner" else "learner0")
            for k in STATUS_METRICS:
                if isinstance(m.get(k), int | float):
                    self.series[name].setdefault(k, []).append((now, float(m[k])))
        for r in new:  # iterations ended since: timed by this sample
            self._its.append((now, r["rollout_s"] + r["update_s"]))

    def report(self) -> dict[str, Any]:
        """Samples, completeness and the slopes (the first iteration, the start-up's, left out)."""
        if "learner" in self.series:
            self.series["learner"]["iteration_s"] = self._its[1:]
        for name in self.processes:  # present, if empty, where no two samples saw iterations
            self.series[name].setdefault(_cpu_key(name), [])
        if "learner" in self.series:
            self.series["learner"].setdefault("cpu_ms_per_decision", [])
        missing = [p for p in self.processes if not self.series[p].get("rss_mb")]
        fits = slopes(self.series)
        return {
            "samples": self.samples,
            "processes": list(self.processes),
            "sampled_every_process": not missing,
            "not_sampled": missing,
            "slopes": fits,
            "any_growth_in_a_week": any(
                m.get("grows_in_a_week") for p in fits.values() for m in p.values()
            ),
            "series": {  # the samples themselves, to refit any window: [[s, value], ...]
                p: {k: [[round(t, 1), round(v, 4)] for t, v in pts] for k, pts in m.items()}
                for p, m in self.series.items()
            },
        }


def run(
    duration_s: float = 3600.0,
    root: str | Path | None = None,
    overrides: tuple[str, ...] = (),
    every_s: float = EVERY_S,
) -> dict[str, Any]:
    """Run the soak for ``duration_s`` seconds of GRPO; returns the report.

    Args:
        duration_s: Seconds from the learner's first iteration to its SIGINT.
        root: Folder of the assets, the run and the logs (default ``runs/bench/soak-<stamp>``).
        overrides: ``KEY=VALUE`` settings over the bench's.
        every_s: Seconds between samples.
    """
    from rl_service.app.fleet.programs import (
        infer_server_argv,
        learner_argv,
        router_argv,
        sim_worker_argv,
    )

    bench = set_up("soak", root, overrides)
    root, roles, fleet, (ep,) = bench.root, bench.roles, bench.fleet, bench.endpoints
    a, c, pub = roles.assets, roles.cfg_path, roles.pub
    sampler = None
    try:
        fleet.spawn_router(router_argv(ep, config=c))
        fleet.spawn("infer0", infer_server_argv("infer0", a["policy"], ep, c, pub))
        for w in ("worker0", "worker1"):
            fleet.spawn(w, sim_worker_argv(w, a["tokenizer"], ep, c, pub))
        learner = fleet.spawn(
            "learner", learner_argv(roles.run, a["policy"], a["pool"], ep, c, pub)
        )
        with StatusTap(roles, ep) as tap:
            sampler = Sampler(fleet, tap, roles.run, PROCESSES)
            wait_first_iteration(fleet, roles.run)  # the clock starts after the start-up
            t0 = time.time()
            next_at = t0
            while time.time() - t0 < duration_s:
                if fleet.dead() or learner.poll() is not None:
                    name = (fleet.dead() or ["learner"])[0]
                    raise RuntimeError(f"{name} exited during the soak:\n{fleet.tail(name)}")
                time.sleep(max(0.0, min(next_at, t0 + duration_s) - time.time()))
                if time.time() - t0 >= duration_s:
                    break
                next_at += every_s
                sampler.sample(time.time() - t0)
        learner.send_signal(signal.SIGINT)
        try:
            learner.wait(timeout=120)
        except subprocess.TimeoutExpired:
            pass
    finally:
        fleet.stop()
    rows = metrics_rows(roles.run)
    return {
        "bench": "soak",
        "duration_s": duration_s,
        "every_s": every_s,
        "iterations": len(rows),
        **(sampler.report() if sampler is not None else {}),
        "exit_codes": fleet.exit_codes,
        "clean_shutdown": all(v == 0 for v in fleet.exit_codes.values()),
        "root": str(root),
        "machine": {"cpus": os.cpu_count(), "load_avg_1m_at_end": os.getloadavg()[0]},
    }
