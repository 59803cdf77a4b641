"""``navrl bench chaos``: the seeded schedule, and short chaos runs that keep the invariants.

The default run's (:data:`tests.fleet.SHORT_CHAOS`, the ``short_chaos`` fixture, whose fleet
the soak's short check shares: one worker per host, one server that serves the old weights
for a second after each publish) stops the server the moment the learner's new weights
arrive (a server slow to swap) and kills a worker;
afterwards every iteration is in ``metrics.jsonl`` once, every trained decision was served
by the iteration's own version (``learner.max_staleness`` 0: the synchronous loop), nothing
was lost or quarantined, the servers serve the learner's latest checkpoint, its state loads
and no process is left. The fleet of two workers per host is the slow test's.
"""

import pytest

from rl_service.app.bench import chaos
from tests.fleet import SHORT_CHAOS

INVARIANTS = ("iterations_once", "own_epoch", "version_bound", "nothing_lost", "no_quarantine",
              "resumable", "served_is_latest", "no_process_left")  # fmt: skip


def test_the_seed_reproduces_the_schedule():
    a = chaos.schedule(7, 1200.0)
    assert a == chaos.schedule(7, 1200.0)
    assert a != chaos.schedule(8, 1200.0)
    assert all(10.0 <= b["t"] - x["t"] <= 40.0 for x, b in zip(a, a[1:], strict=False))
    assert a[-1]["t"] < 1200.0 - chaos.QUIET_S
    assert {f["kind"] for f in a} == set(chaos.KINDS)  # 20 minutes: every kind is tried
    assert all(f["target"] == "routerB" for f in a if f["kind"] == "cut")
    assert all(f["target"] in chaos.SERVERS for f in a if f["kind"] == "swap")
    one = chaos.schedule(7, 1200.0, per_host=1)
    assert {f["target"] for f in one if f["kind"] in ("kill", "stop")} <= {
        "worker0", "worker1", *chaos.SERVERS, "learner"
    }  # fmt: skip


def _check(report: dict, plan: list) -> None:
    assert report["schedule"] == plan
    inv = report["invariants"]
    for name in INVARIANTS:
        assert inv[name]["ok"], (name, inv[name], report["faults_done"], report["unexpected_exits"])


def test_a_server_slow_to_swap_and_a_kill_keep_every_invariant(short_chaos):
    s = SHORT_CHAOS
    plan = chaos.schedule(
        s["seed"], s["duration_s"], s["gap_s"], s["quiet_s"], s["per_host"], s["servers"]
    )
    kinds = [f["kind"] for f in plan]
    assert "kill" in kinds and "swap" in kinds, plan
    _check(short_chaos, plan)
    done = short_chaos["faults_done"]
    assert any(d["kind"] == "kill" and d["done"].startswith("SIGKILL") for d in done), done
    stopped = [d for d in done if d["kind"] == "swap" and d["done"].startswith("SIGSTOP")]
    assert stopped, done  # a server stopped right at a publish, before its swap
    # version_bound at max_staleness 0: no trained decision older than its iteration's version,
    # though infer0 served the old weights for 1 s after every publish (slow_swap_s)
    assert "at most 0 versions old" in short_chaos["invariants"]["version_bound"]["detail"]
    assert short_chaos["iterations"] >= 2


@pytest.mark.slow  # two workers per host, nine processes: 150 s or more on a loaded machine
def test_a_short_chaos_run_of_the_full_fleet_keeps_the_invariants(tmp_path):
    seed, duration, gap, quiet = 1, 30.0, (5.0, 8.0), 10.0
    plan = chaos.schedule(seed, duration, gap, quiet)
    report = chaos.run(duration, seed, tmp_path, gap_s=gap, quiet_s=quiet)
    _check(report, plan)
