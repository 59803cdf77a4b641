"""``navrl bench soak``: slopes by hand, and short real soaks whose sampler saw every process.

The short checks test completeness, never timing: every process of the fleet was sampled
(RSS, fds, threads), the status metrics of the server and the learner arrived (frame cache,
replay guard, membership tables), the learner's iteration times (wall and CPU) are there, and
each series has its slope, SE and flag. CPU seconds per iteration and the second half's fit
are checked by hand. The default one samples the short chaos run's fleet (the
``short_chaos`` fixture: one start-up for both benches); ``soak.run``'s own fleet is ``slow``.
"""

import json
import math
import os

import pytest

from rl_service.app.bench.fleetrun import MetricsTail
from rl_service.app.bench.procstat import ols_slope, proc_cpu_s
from rl_service.app.bench.soak import CpuPerIteration, block_slope, slopes


def test_ols_slope_by_hand():
    # t = 0, 1, 2, 3; y = 1, 3, 2, 4: t_mean 1.5, y_mean 2.5, Sxx = 5,
    # Sxy = (-1.5)(-1.5) + (-0.5)(0.5) + (0.5)(-0.5) + (1.5)(1.5) = 4, slope 0.8;
    # residuals y - 2.5 - 0.8 (t - 1.5): -0.3, 0.9, -0.9, 0.3; s^2 = 1.8 / 2 = 0.9;
    # se = sqrt(0.9 / 5) = sqrt(0.18)
    slope, se = ols_slope([0, 1, 2, 3], [1, 3, 2, 4])
    assert slope == pytest.approx(0.8)
    assert se == pytest.approx(0.18**0.5)
    assert ols_slope([0, 1], [1, 2]) is None  # under 3 points


def test_a_steady_growth_is_flagged_and_a_flat_series_is_not():
    hour = 3600.0
    grow = [(k * hour / 10, 100.0 + 10.0 * k) for k in range(11)]  # +100 MB per hour
    flat = [(k * hour / 10, 100.0 + (k % 2)) for k in range(11)]
    out = slopes({"p": {"rss_mb": grow, "fds": flat}})
    assert out["p"]["rss_mb"]["slope_per_h"] == pytest.approx(100.0)
    assert out["p"]["rss_mb"]["grows_in_a_week"] is True  # 16,800 MB a week
    assert out["p"]["fds"]["grows_in_a_week"] is False


def test_the_second_half_fit_leaves_the_start_up_out():
    hour = 3600.0
    # a start-up step (0 -> 50 MB at t = 0.1 h), then flat: the full fit sees a slope, the
    # second half (t >= 0.5 h: the points at 0.5 ... 1.0 h, all 150) sees none
    ys = [100.0] + [150.0] * 10
    out = slopes({"p": {"rss_mb": [(k * hour / 10, y) for k, y in enumerate(ys)]}})["p"]["rss_mb"]
    assert out["slope_per_h"] > 10
    assert out["second_half_slope_per_h"] == pytest.approx(0.0)
    assert out["second_half_se_per_h"] == pytest.approx(0.0)
    # 1, 3, 2, 4 at t = 0.7 ... 1.0 h after three points before the middle: by hand (above),
    # slope 0.8 per 0.1 h = 8 per h
    ts = [0.1, 0.2, 0.3, 0.7, 0.8, 0.9, 1.0]  # span 0.1 .. 1.0 h: the middle is 0.55 h
    ys = [9.0, 9.0, 9.0, 1.0, 3.0, 2.0, 4.0]
    pts = [(t * hour, y) for t, y in zip(ts, ys, strict=True)]
    assert slopes({"p": {"x": pts}})["p"]["x"]["second_half_slope_per_h"] == pytest.approx(8.0)


def test_a_warm_up_that_levels_off_is_not_flagged_and_a_leak_in_both_halves_is():
    hour = 3600.0
    # +40 MB over the first 0.2 h, then flat: the full fit's slope (23.4 MB/h, SE 6.3) is
    # significant and its week (3,927 MB) far past 0.5 x mean, but the second half is flat
    warm = [(k * hour / 20, 100.0 + 40.0 * min(k, 4) / 4) for k in range(21)]
    out = slopes({"p": {"rss_mb": warm}})["p"]["rss_mb"]
    assert out["slope_per_h"] > 2 * out["se_per_h"] and out["week_growth"] > 0.5 * out["mean"]
    assert out["second_half_slope_per_h"] == pytest.approx(0.0)
    assert out["grows_in_a_week"] is False
    # the same warm-up, then +1 MB per 0.05 h (20 MB/h) to the end: flagged
    leak = [(t, y + 20.0 * max(0.0, t / hour - 0.2)) for t, y in warm]
    out = slopes({"p": {"rss_mb": leak}})["p"]["rss_mb"]
    assert out["second_half_slope_per_h"] == pytest.approx(20.0)
    assert out["grows_in_a_week"] is True


def test_block_slope_by_hand():
    # 6 points in 3 blocks: (t 0.5, y 2), (2.5, 2), (4.5, 5); t_mean 2.5, y_mean 3, Sxx 8,
    # Sxy (-2)(-1) + 0 + (2)(2) = 6: slope 0.75; residuals 0.5, -1, 0.5: s^2 = 1.5 / 1,
    # se = sqrt(1.5 / 8)
    slope, se = block_slope([0, 1, 2, 3, 4, 5], [1, 3, 2, 2, 4, 6], blocks=3)
    assert slope == pytest.approx(0.75)
    assert se == pytest.approx((1.5 / 8) ** 0.5)
    assert block_slope([0, 1, 2, 3, 4], [1, 3, 2, 2, 4], blocks=3) is None  # < 2 a block


def test_a_wander_is_not_a_growth_though_every_point_fit_says_so():
    # an hour of samples 20 s apart that follow a 27-minute swing of +-0.2 around 1: the fit
    # of all 180 points (and of the second half) finds a slope over 2 of its SEs and a week
    # of it past half the mean; the 15 block means (4 minutes each) find it within 1 SE
    pts = [
        (k * 20.0, 1.0 + 0.2 * math.sin(2 * math.pi * k * 20.0 / 1620.0 + 2.0)) for k in range(180)
    ]
    out = slopes({"p": {"iteration_cpu_s": pts}})["p"]["iteration_cpu_s"]
    assert out["slope_per_h"] > 2 * out["se_per_h"] and out["week_growth"] > 0.5 * out["mean"]
    assert out["second_half_slope_per_h"] > 2 * out["second_half_se_per_h"]
    assert out["block_slope_per_h"] < out["block_se_per_h"]
    assert out["grows_in_a_week"] is False
    # the same swing on a steady climb of 0.5 per hour: flagged by every fit
    climb = [(t, y + 0.5 * t / 3600.0) for t, y in pts]
    out = slopes({"p": {"iteration_cpu_s": climb}})["p"]["iteration_cpu_s"]
    assert out["block_slope_per_h"] > 2 * out["block_se_per_h"]
    assert out["grows_in_a_week"] is True


def test_cpu_seconds_per_iteration_between_samples_by_hand():
    meter = CpuPerIteration()
    assert meter.add(100, 5.0, 1) is None  # a new process: no mark yet (its start-up)
    assert meter.add(100, 6.0, 1) is None  # no new iteration: still no mark
    assert meter.add(100, 7.0, 3) is None  # the mark: 7 s at 3 iterations
    assert meter.add(100, 8.5, 6) == pytest.approx(0.5)  # 1.5 s over 3 iterations
    assert meter.add(100, 9.0, 6) is None  # none completed: the mark stays at 8.5 s, 6
    assert meter.add(100, 10.5, 7) == pytest.approx(2.0)  # 2 s over 1 iteration
    assert meter.add(200, 1.0, 8) is None  # restarted: its CPU count started over
    assert meter.add(200, 3.0, 9) is None  # its first iteration: the mark
    assert meter.add(200, 4.0, 11) == pytest.approx(0.5)
    assert meter.add(200, 5.0, 10) is None  # rows trimmed (a resume): starts over
    assert meter.add(200, None, 12) is None  # gone
    assert meter.add(200, 6.0, 12) is None  # back: a new mark first
    assert meter.add(200, 7.0, 14) is None
    assert meter.add(200, 8.0, 16) == pytest.approx(0.5)


def test_the_metrics_tail_reads_each_row_once_through_a_torn_line_and_a_trim(tmp_path):
    from learner.grpo.runstate import trim_metrics

    def row(i, run=0):  # run: a second try of iteration i (after a resume) differs
        return json.dumps({"iteration": i, "decisions": 10.0 * i, "try": run}) + "\n"

    def its(rows):
        return [(r["iteration"], r["try"]) for r in rows]

    tail = MetricsTail(tmp_path, ("decisions",))
    assert tail.read() == [] and tail.count == 0  # no file yet
    path = tmp_path / "metrics.jsonl"
    path.write_text(row(1) + row(2))
    assert its(tail.read()) == [(1, 0), (2, 0)] and tail.count == 2
    assert tail.read() == [] and tail.count == 2  # nothing new
    with path.open("a") as f:
        f.write(row(3) + row(4)[:10])  # iteration 4 half-written: it waits
    assert its(tail.read()) == [(3, 0)] and tail.count == 3
    with path.open("a") as f:
        f.write(row(4)[10:] + row(5))
    assert its(tail.read()) == [(4, 0), (5, 0)] and tail.count == 5
    assert tail.totals == {"decisions": 150.0}  # 10 + 20 + 30 + 40 + 50
    assert trim_metrics(tmp_path, 3) == 2  # a resume from iteration 3: a new file, 3 rows
    assert tail.read() == [] and tail.count == 3  # rows 1-3 were returned already
    assert tail.totals == {"decisions": 60.0}  # the file's rows: 10 + 20 + 30
    with path.open("a") as f:
        f.write(row(4, 1) + row(5, 1))
    assert its(tail.read()) == [(4, 1), (5, 1)] and tail.count == 5
    # killed and resumed from 3 again, rows 4 and 5 run a third time before the next read
    # (the file rewritten in place, as a freed inode come back would look): they are new
    path.write_text(row(1) + row(2) + row(3) + row(4, 2) + row(5, 2) + row(6, 2))
    assert its(tail.read()) == [(4, 2), (5, 2), (6, 2)] and tail.count == 6
    assert tail.totals == {"decisions": 210.0}
    with path.open("a") as f:
        f.write('{"iteration": 7, "dec\n' + row(7))  # a torn line, then appended to
    assert its(tail.read()) == [(7, 0)] and (tail.count, tail.torn) == (7, 1)
    path.write_text(row(1))  # cut shorter than what was read: from the start, nothing new
    assert tail.read() == [] and (tail.count, tail.torn) == (1, 0)


def test_proc_cpu_s_reads_this_process():
    sum(k * k for k in range(200_000))  # some CPU time of our own
    t = os.times()
    cpu = proc_cpu_s(os.getpid())
    # /proc and times() count the same clock ticks; the read itself may add a tick or two
    assert t.user + t.system - 0.02 <= cpu <= t.user + t.system + 0.5
    assert proc_cpu_s(2**22 + 12345) is None  # above pid_max's default: no such process


def _check_samples(report: dict, soak) -> None:
    assert report["sampled_every_process"], report["not_sampled"]
    s = report["slopes"]
    for proc in soak.PROCESSES:
        for metric in ("rss_mb", "fds", "threads"):
            assert s[proc][metric]["n"] >= 2, (proc, metric, s[proc])
    for metric in ("cached_episodes", "replay_guard_entries", "membership_entries"):
        assert s["infer0"][metric]["n"] >= 1, (metric, s["infer0"])
    learner = ("replay_guard_entries", "membership_entries", "iteration_s", "iteration_cpu_s")
    for metric in (*learner, "cpu_ms_per_decision"):
        assert metric in s["learner"], s["learner"]
    for proc in set(soak.PROCESSES) - {"learner"}:  # every process's CPU s per iteration
        assert "cpu_s_per_iteration" in s[proc], (proc, s[proc])
    assert len(report["series"]["learner"]["rss_mb"]) == s["learner"]["rss_mb"]["n"]
    full = [m for p in s.values() for m in p.values() if m["n"] >= 3]
    assert full and all({"slope_per_h", "se_per_h", "grows_in_a_week"} <= set(m) for m in full)


def test_the_sampler_saw_every_process_of_the_short_chaos_fleet(short_chaos):
    from rl_service.app.bench import soak

    assert short_chaos["clean_shutdown"], short_chaos["exit_codes"]
    report = short_chaos["soak"]
    assert set(soak.PROCESSES) <= set(report["processes"]), report["processes"]
    _check_samples(report, soak)


@pytest.mark.slow  # its own fleet: about 110 s on a loaded machine
def test_a_short_soak_samples_every_process(tmp_path):
    from rl_service.app.bench import soak

    report = soak.run(35.0, tmp_path, every_s=3.0)
    assert report["clean_shutdown"], report["exit_codes"]
    _check_samples(report, soak)
