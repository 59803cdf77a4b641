"""The asynchronous loop's bookkeeping, with a fake fleet and a fake trainer (no zenoh, no model).

:class:`learner.grpo.asyncloop.AsyncLoop` drives a fake :class:`Fleet` whose one worker
finishes each job a few steps after it was sent, with every decision stamped by the version
the fake servers hold (they swap to a published version a few steps after it went out, so
episodes span swaps and some groups arrive too stale, unless the servers announce their
swap and new groups wait for it). The fake trainer's update is slow:
the loop must keep stepping the fleet while it runs. Checked: the work in memory never
exceeds ``(eta + 1) B``, every trained decision is at most eta versions old, no job is
trained twice, discards are counted, and each iteration is handed over once, in order.
"""

import threading
import time

import numpy as np
import pytest

from learner.grpo.asyncloop import AsyncLoop
from learner.grpo.dispatcher import Dispatcher
from learner.grpo.fleet import Pump
from learner.grpo.pool import PoolEntry, PoolSampler
from rl_service.config import load_config
from rl_service.net.messages import RolloutResult

B, G = 2, 2


class FakeFleet:
    """One worker; a job's G results come ``lag`` steps after it is sent."""

    def __init__(self, lag: int, swap_delay: int) -> None:
        self.stop = threading.Event()
        self.lag, self.swap_delay = lag, swap_delay
        self.steps = 0
        self.served = 0  # the version the fake servers hold
        self.published: list[tuple[int, int]] = []  # (version, step it went out)
        self.sent: list[tuple[int, object, int]] = []  # (due step, job, version at start)
        self.peak = 0
        self.announce = False  # servers that do not announce: the loop cannot wait for them

    def served_versions(self) -> list[int]:
        return [self.served] if self.announce else []

    def seal(self, jobs):
        return jobs

    def dispatcher(self) -> Dispatcher:
        return Dispatcher(60.0)

    def step(self, pump: Pump, accept, wait_s: float = 0.2) -> None:
        self.steps += 1
        if not pump.disp.workers:
            pump.pending += pump.disp.worker_joined("w0")
        for v, at in self.published:
            if self.steps - at >= self.swap_delay:
                self.served = max(self.served, v)
        for a in [a for a in pump.pending if a.worker]:
            self.sent.append((self.steps + self.lag, a.job, self.served))
        pump.pending = [a for a in pump.pending if not a.worker]
        due = [s for s in self.sent if s[0] <= self.steps]
        self.sent = [s for s in self.sent if s[0] > self.steps]
        for _, job, started in due:  # decisions by the version at start, then the one now
            for g in job.group_indices:
                r = _result(job, g, [started, self.served])
                if accept(r) and pump.disp.on_result(r):
                    pump.got.append(r)
        time.sleep(0.002)


def _result(job, g: int, versions: list[int]) -> RolloutResult:
    t = len(versions)
    return RolloutResult(
        job_id=job.job_id,
        iteration=job.iteration,
        seed=job.seed,
        group_index=g,
        worker_id="w0",
        task=job.task,
        scene_hash=job.scene_hash,
        instruction="go",
        tokens=np.zeros((t, 5), np.int32),
        logprobs=np.full((t, 5), -1.0, np.float32),
        policy_versions=np.asarray(versions, np.int64),
        events=np.zeros(t, np.uint8),
        frames=np.zeros((t, 4, 4, 3), np.uint8),
        metrics={},
        reward=float(g),  # the group's rewards differ: every group is informative
        reward_terms={},
        success=bool(g),
    )


class FakeTrainer:
    """An update that takes a while; records what it trained and how the fleet moved."""

    def __init__(self, fleet: FakeFleet, seconds: float) -> None:
        self.fleet, self.seconds = fleet, seconds
        self.ranks = type("R", (), {"world": 1})()
        self.trained: list[list[RolloutResult]] = []
        self.steps_during: list[int] = []

    def update(self, results):
        s0 = self.fleet.steps
        time.sleep(self.seconds)
        self.trained.append(results)
        self.steps_during.append(self.fleet.steps - s0)
        return {"loss": 0.0, "behaviour_weight_mean": 1.0}


@pytest.mark.parametrize(("eta", "announce"), [(1, False), (1, True), (2, False)])
def test_async_loop_keeps_the_bound_and_overlaps_the_update(eta, announce):
    cfg = load_config(
        None,
        [
            f"learner.max_staleness={eta}",
            f"learner.grpo.batch_seeds={B}",
            f"learner.grpo.group_size={G}",
        ],
    )
    pool = [PoolEntry("objectnav", f"s{i}", f"{i:016x}", 100 + i, 1, 2) for i in range(12)]
    sampler = PoolSampler(pool, {"mixed": 1.0, "always": 0.0, "never": 0.0}, 0)
    fleet = FakeFleet(lag=3, swap_delay=8)
    fleet.announce = announce
    trainer = FakeTrainer(fleet, 0.05)
    records: list[tuple[int, dict]] = []

    def publish(v: int) -> None:
        fleet.published.append((v, fleet.steps))

    loop = AsyncLoop(
        cfg, fleet, sampler, trainer, "c" * 64, 3, 0, publish,
        lambda it, rec: records.append((it, rec)), lambda disp, it: [],
    )  # fmt: skip
    assert loop.run(0, 8) == 8
    assert [it for it, _ in records] == list(range(1, 9))  # each once, in order
    assert all(n > 0 for n in trainer.steps_during)  # the fleet kept stepping meanwhile
    for (it, rec), batch in zip(records, trainer.trained, strict=True):
        assert rec["policy_version"] == it
        assert rec["in_flight"] + rec["buffered"] <= (eta + 1) * B
        lags = [it - 1 - int(v) for r in batch for v in r.policy_versions]
        assert max(lags) <= eta and rec["staleness_max"] == max(lags)
        assert rec["groups_trained"] == B and len(batch) == B * G
        assert all(j.startswith("e3s") for j in rec["trained_jobs"])  # the start's epoch
    jobs = [j for _, rec in records for j in rec["trained_jobs"]]
    assert len(jobs) == len(set(jobs))
    assert any(rec["staleness_max"] >= 1 for _, rec in records)  # episodes spanned swaps
    discarded = sum(rec["stale_groups_discarded"] for _, rec in records)
    if eta == 1 and not announce:  # servers swap late: some groups too stale, counted
        assert discarded > 0
    if announce:  # new groups wait for the servers' swap: none is too stale
        assert discarded == 0
