"""``navrl bench soak``: slopes by hand, and short real soaks whose sampler saw every process.

The short checks test completeness, never timing: every process of the fleet was sampled
(RSS, fds, threads), the status metrics of the server and the learner arrived (frame cache,
replay guard, membership tables), the learner's iteration time is there, and each series has
its slope, SE and flag. The default one samples the short chaos run's fleet (the
``short_chaos`` fixture: one start-up for both benches); ``soak.run``'s own fleet is ``slow``.
"""

import pytest

from rl_service.app.bench.procstat import ols_slope
from rl_service.app.bench.soak import slopes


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


def _check_samples(report: dict, soak) -> None:
    assert report["sampled_every_process"], report["not_sampled"]
    s = report["slopes"]
    for proc in soak.PROCESSES:
        for metric in ("rss_mb", "fds", "threads"):
            assert s[proc][metric]["n"] >= 2, (proc, metric, s[proc])
    for metric in ("cached_episodes", "replay_guard_entries", "membership_entries"):
        assert s["infer0"][metric]["n"] >= 1, (metric, s["infer0"])
    for metric in ("replay_guard_entries", "membership_entries", "iteration_s"):
        assert metric in s["learner"], s["learner"]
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
