"""``navrl bench chaos``: the seeded schedule, and a short chaos run with a kill (<= 30 s).

The short run's schedule (seed :data:`SEED`) kills a simulator worker; afterwards every
iteration is in ``metrics.jsonl`` once, nothing was lost or quarantined, the servers serve
the learner's latest checkpoint, its state loads and no process is left.
"""

from rl_service.app.bench import chaos

SEED, DURATION, GAP, QUIET = 1, 30.0, (5.0, 8.0), 10.0


def test_the_seed_reproduces_the_schedule():
    a = chaos.schedule(7, 1200.0)
    assert a == chaos.schedule(7, 1200.0)
    assert a != chaos.schedule(8, 1200.0)
    assert all(10.0 <= b["t"] - x["t"] <= 40.0 for x, b in zip(a, a[1:], strict=False))
    assert a[-1]["t"] < 1200.0 - chaos.QUIET_S
    assert {f["kind"] for f in a} == set(chaos.KINDS)  # 20 minutes: every kind is tried
    assert all(f["target"] == "routerB" for f in a if f["kind"] == "cut")


def test_a_short_chaos_run_with_a_kill_keeps_the_invariants(tmp_path):
    plan = chaos.schedule(SEED, DURATION, GAP, QUIET)
    assert any(f["kind"] == "kill" for f in plan), plan
    report = chaos.run(DURATION, SEED, tmp_path, gap_s=GAP, quiet_s=QUIET)
    assert report["schedule"] == plan
    done = report["faults_done"]
    assert any(d["kind"] == "kill" and d["done"].startswith("SIGKILL") for d in done), done
    inv = report["invariants"]
    for name in ("iterations_once", "own_epoch", "nothing_lost", "no_quarantine", "resumable",
                 "served_is_latest", "no_process_left"):  # fmt: skip
        assert inv[name]["ok"], (name, inv[name], report["unexpected_exits"])
    assert "version_bound" in inv  # reported (see chaos's docstring), not asserted here
