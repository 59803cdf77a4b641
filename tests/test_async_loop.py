"""Asynchronous GRPO over a real fleet: the staleness bound holds with a slow learner or worker.

A router, an inference server and simulator workers run as real processes on loopback
(:class:`tests.fleet.Fleet`); the learner runs in this process
(:func:`learner.grpo.process.main` on a thread) with ``learner.max_staleness = 1``, so its
update can be made slow by wrapping :meth:`GRPOTrainer.update`: it waits for the next groups'
results on the wire (a :class:`tests.fleet.Tap`), not for a fixed time. A slow worker is a worker
in this process whose jobs wait before they start. In both: every iteration is written
once, no job is dropped, every trained decision is at most eta versions old, and the work
in flight never exceeds ``(eta + 1) B`` groups. Also: a learner killed mid-run and restarted
trains no job of the dead start and writes every iteration once.
"""

import hashlib
import json
import threading
import time

import numpy as np
import pytest

from learner.grpo.pool import PoolEntry, save_pool
from rl_service.config import load_config
from tests.fleet import KEY, Fleet, StatusWatch, Tap

ETA, B = 1, 2
ITERATIONS = 4  # of the slow learner's run
ASYNC = [f"learner.max_staleness={ETA}", f"learner.grpo.batch_seeds={B}"]
SCENES = [f"{t}-train-000{i}" for i in range(2) for t in ("apartment", "house", "commercial")]


@pytest.fixture()
def pool(tmp_path):
    """Six scenes, so (eta + 1) B = 4 groups can be in flight on distinct scenes."""
    path = tmp_path / "pool6.json"
    entries = [
        PoolEntry("objectnav", s, hashlib.sha256(s.encode()).hexdigest()[:16], 11 + i, 1, 2)
        for i, s in enumerate(SCENES)
    ]
    save_pool(entries, path)
    return path


def _run_learner(fleet, run, pool, iterations, sets=(), timeout=300.0) -> list[dict]:
    """The learner in this process until it finishes ``iterations``; its metrics rows.

    ``timeout`` is generous: at load 11 on 2 cores the server once left a request 60 s
    unanswered (an infrastructure failure: waited out and retried, not a dropped job).
    """
    from learner.grpo.process import LearnerArgs, main

    cfg = load_config(None, [*fleet.sets, *ASYNC, *sets])
    args = LearnerArgs(
        "l0", str(run), str(fleet.assets / "sft.safetensors"), str(pool), (fleet.ep,), iterations
    )
    stop, out = threading.Event(), {}
    t = threading.Thread(target=lambda: out.update(rc=main(cfg, args, stop)), daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        stop.set()
        t.join(30)
        pytest.fail(f"learner did not finish {iterations} iterations in {timeout:g} s")
    assert out.get("rc") == 0
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


def _check_bounds(rows: list[dict], iterations: list[int]) -> None:
    assert [r["iteration"] for r in rows] == iterations  # each written once, in order
    for r in rows:
        assert r["dropped_jobs"] == 0 and "dropped" not in r
        assert r["max_staleness"] == ETA
        assert r["staleness_max"] <= ETA, r
        assert len(r["staleness_histogram"]) <= ETA + 1
        assert r["in_flight"] + r["buffered"] <= (ETA + 1) * B
        assert 0 <= r["learner_busy_fraction"] <= 1 and 0 <= r["fleet_busy_fraction"] <= 1
        assert "behaviour_weight_mean" in r  # decoupled: the default at eta >= 1
    jobs = [j for r in rows for j in r["trained_jobs"]]
    assert len(jobs) == len(set(jobs))  # no group trained twice


def test_slow_learner_keeps_the_bound_and_the_fleet_busy(assets, tmp_path, pool, monkeypatch):
    from learner.grpo.trainer import GRPOTrainer
    from rl_service.net.messages import RolloutResult

    monkeypatch.setenv("NAVRL_FLEET_KEY", KEY)
    fleet = Fleet(assets, tmp_path)
    results = Tap(fleet.ep, "navrl/results", RolloutResult, sets=fleet.sets)
    g = load_config(None, fleet.sets).learner.grpo.group_size
    seen: dict[str, dict[int, RolloutResult]] = {}  # job id -> group index -> result
    updates: list[int] = []
    slow = GRPOTrainer.update

    def update(self, batch):
        """The learner is the bottleneck: an update (all but the last) ends only once a group
        it does not train came back whole and informative, every decision served by the
        version being updated. That group is trained by the next update, one version on
        (the gate trains in finishing order; at most (eta + 1) B groups exist, B of them
        this batch), so a one-version-old decision is trained on any machine's speed."""
        updates.append(len(batch))
        version, mine = self.policy.policy_version, {r.job_id for r in batch}

        def next_wave(_key, r) -> bool:
            seen.setdefault(r.job_id, {})[r.group_index] = r
            return any(
                job not in mine
                and len(members) == g
                and all((m.policy_versions == version).all() for m in members.values())
                and np.ptp([m.reward for m in members.values()]) > 0
                for job, members in seen.items()
            )

        if len(updates) < ITERATIONS:  # the last one: no update after it trains what comes
            results.wait(next_wave, 120)
        return slow(self, batch)

    monkeypatch.setattr(GRPOTrainer, "update", update)
    try:
        run = tmp_path / "run"
        rows = _run_learner(fleet, run, pool, ITERATIONS, ["learner.grpo.refill=true"])
    finally:
        results.close()
        fleet.stop()
    _check_bounds(rows, list(range(1, ITERATIONS + 1)))
    assert rows[-1]["policy_version"] == sum(r["groups_trained"] > 0 for r in rows)
    # rollouts ran while it updated: decisions trained one version after they were served
    assert all(r["staleness_max"] == 1 for r in rows[1:] if r["groups_trained"]), rows
    # how much the busy fractions overlap depends on the machine (under load their sum was
    # 1.4-1.8; on a quiet one the fleet idles through most of a slow update: fresh-clone
    # CI), so the overlap is shown by the one-version-old decisions above; _check_bounds
    # checks each fraction is in [0, 1]


@pytest.mark.slow  # ~70 s on 2 shared cores
def test_slow_worker_keeps_the_bound(assets, tmp_path, pool, monkeypatch):
    import sim_worker.worker as worker

    monkeypatch.setenv("NAVRL_FLEET_KEY", KEY)
    lockstep = worker._lockstep

    def slow(*a, **kw):
        time.sleep(2.0)  # every job of this worker starts late: its groups are overtaken
        return lockstep(*a, **kw)

    monkeypatch.setattr(worker, "_lockstep", slow)
    fleet = Fleet(assets, tmp_path, workers=("w0",))
    stop = threading.Event()
    cfg = load_config(None, fleet.sets)
    args = worker.WorkerArgs("wslow", str(assets / "rvq.safetensors"), (fleet.ep,))
    t = threading.Thread(target=worker.main, args=(cfg, args, stop), daemon=True)
    t.start()
    try:
        rows = _run_learner(fleet, tmp_path / "run", pool, 4, ["learner.grpo.placebo=true"])
    finally:
        stop.set()
        t.join(30)
        fleet.stop()
    _check_bounds(rows, [1, 2, 3, 4])
    assert sum(r["groups_trained"] for r in rows) == 4 * B  # no refill: B groups each


@pytest.mark.slow
def test_killed_async_learner_resumes_without_training_a_dead_starts_job(assets, tmp_path, pool):
    fleet = Fleet(assets, tmp_path)
    run = tmp_path / "run"
    try:
        watch = StatusWatch(fleet.ep)
        learner = fleet.learner(run, 6, pool=pool, sets=ASYNC)
        watch.wait(lambda r: r.role == "learner" and r.metrics.get("iteration", 0) >= 2, 150)
        watch.close()
        learner.kill()  # mid-run: jobs in flight, groups buffered
        learner.wait(30)
        state = json.loads((run / "learner_state.json").read_text())
        assert fleet.learner(run, 4, pool=pool, sets=ASYNC).wait(timeout=150) == 0
    finally:
        fleet.stop()
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    _check_bounds(rows, [1, 2, 3, 4])
    resumed = [r for r in rows if r["iteration"] > state["iteration"]]
    assert resumed and all(r["epoch"] == 1 for r in resumed)
    assert all(j.startswith("e1s") for r in resumed for j in r["trained_jobs"])
