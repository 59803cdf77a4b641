"""The learner's dynamic sampling (refill) and fresh seeds, with a fake fleet."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import pytest

from learner.grpo.pool import PoolEntry, PoolSampler
from learner.grpo.process import collect_iteration
from rl_service.config import load_config

CODEBOOK = "0" * 64


class FakeFleet:
    """``collect`` answers every job with G results whose rewards ``rewards(job)`` gives."""

    def __init__(self, rewards):
        self.rewards, self.stop, self.batches = rewards, threading.Event(), []

    def collect(self, jobs, it):
        self.batches.append([j.job_id for j in jobs])
        out = []
        for j in jobs:
            for g, r in zip(j.group_indices, self.rewards(j), strict=True):
                out.append(SimpleNamespace(job_id=j.job_id, group_index=g, reward=r))
        return out, SimpleNamespace(redispatches=0, duplicates=0, failures=1, invalid=0, dropped={})


def _pool(n=40):
    return [PoolEntry("vln", f"house-train-{i:04d}", f"h{i}", 100 + i, 1, 4) for i in range(n)]


def _cfg(*sets):
    return load_config(None, ["learner.grpo.batch_seeds=4", "learner.grpo.group_size=4", *sets])


def test_refill_stops_at_its_bound_when_no_group_differs():
    cfg = _cfg("learner.grpo.refill=true", "learner.grpo.refill_max_factor=2.5")
    fleet = FakeFleet(lambda job: [1.0] * 4)  # every group scores alike: no gradient anywhere
    roll = collect_iteration(fleet, PoolSampler(_pool(), {"mixed": 1.0}, 0), cfg, 3, 0, CODEBOOK)
    # B 4: 4 seeds, then refills of 4 and 2 (the bound: 2.5 x 4 = 10 seeds in all)
    assert [len(b) for b in fleet.batches] == [4, 4, 2] and len(roll.entries) == 10
    assert roll.refills == 2 and len({e.scene_id for e in roll.entries}) == 10  # distinct
    assert roll.counts["failures"] == 3  # summed over the three dispatch rounds
    assert [b[0][:6] for b in fleet.batches[1:]] == ["it3r1-", "it3r2-"]


def test_refill_draws_only_what_is_missing():
    cfg = _cfg("learner.grpo.refill=true")
    seen = []

    def rewards(job):  # every other seed's group differs
        seen.append(job.seed)
        return [0.0, 1.0, 0.0, 0.0] if len(seen) % 2 else [1.0] * 4

    fleet = FakeFleet(rewards)
    roll = collect_iteration(fleet, PoolSampler(_pool(), {"mixed": 1.0}, 0), cfg, 0, 0, CODEBOOK)
    # 4 seeds: 2 informative; refill 2: 1 more; refill 1: 1 more -> 4 informative
    assert [len(b) for b in fleet.batches] == [4, 2, 1] and roll.refills == 2
    informative = {r.job_id for r in roll.results if r.reward != 1.0}
    assert len(informative) == 4


def test_no_refill_is_the_papers_batch():
    fleet = FakeFleet(lambda job: [1.0] * 4)
    roll = collect_iteration(fleet, PoolSampler(_pool(), {"mixed": 1.0}, 0), _cfg(), 0, 0, CODEBOOK)
    assert [len(b) for b in fleet.batches] == [4] and roll.refills == 0


def test_fresh_seeds_across_iterations_and_a_restart():
    # 12 entries, B 4: three iterations see every entry once, also across a restart
    cfg = _cfg()
    pool = _pool(12)
    sampler = PoolSampler(pool, {"mixed": 1.0}, 7)
    fleet = FakeFleet(lambda job: [0.0, 1.0, 0.0, 1.0])
    first = collect_iteration(fleet, sampler, cfg, 0, 0, CODEBOOK).entries
    import json

    state = json.loads(json.dumps(sampler.state()))  # what the learner checkpoints
    resumed = PoolSampler.from_state(pool, {"mixed": 1.0}, state)
    later = [collect_iteration(fleet, resumed, cfg, it, 0, CODEBOOK).entries for it in (1, 2)]
    keys = [e.key for e in first + later[0] + later[1]]
    assert len(keys) == 12 and len(set(keys)) == 12 and resumed.revisits == 0
    again = collect_iteration(fleet, resumed, cfg, 3, 0, CODEBOOK).entries  # the pool is used up
    assert resumed.revisits == 4 and {e.key for e in again} <= set(keys)


def test_refill_with_too_few_scenes_left_says_so():
    cfg = _cfg("learner.grpo.refill=true")
    fleet = FakeFleet(lambda job: [1.0] * 4)
    with pytest.raises(ValueError, match="distinct scenes"):
        collect_iteration(fleet, PoolSampler(_pool(6), {"mixed": 1.0}, 0), cfg, 0, 0, CODEBOOK)
