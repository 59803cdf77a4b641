"""The staleness gate of asynchronous GRPO on hand-worked event sequences, and its metrics."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from learner.grpo.staleness import StalenessGate, admissible, oldest_version, staleness_metrics


def _group(*versions):
    """A group's members as their served versions: ``_group([0, 0, 1], [1, 1])``."""
    return [SimpleNamespace(policy_versions=np.asarray(v, np.int64)) for v in versions]


def _bounded(gate: StalenessGate) -> None:
    assert gate.running + gate.buffered <= gate.limit


def test_dispatch_bound_and_admission_by_hand():
    # eta 1, B 2: at most (1 + 1) x 2 = 4 groups running plus buffered
    gate = StalenessGate(max_staleness=1, batch_groups=2)
    for j in "abcd":
        assert gate.can_dispatch()
        gate.dispatched(j)
    assert gate.capacity() == 0 and not gate.can_dispatch()
    with pytest.raises(RuntimeError, match="staleness bound"):
        gate.dispatched("e")
    # a, b finish, served by version 0; finishing frees no room (they wait in the buffer)
    assert gate.finished("a", oldest_version(_group([0, 0], [0])))
    assert gate.finished("b", 0)
    assert (gate.running, gate.buffered, gate.capacity()) == (2, 2, 0)
    _bounded(gate)
    # the update at v = 0 trains a, b: room for 2 more, which start at v = 1
    assert gate.batch() == ["a", "b"]
    gate.updated()
    assert gate.version == 1 and gate.capacity() == 2
    gate.dispatched("e")
    gate.dispatched("f")
    _bounded(gate)
    # c (dispatched at 0, served by 0) is 1 version old at v = 1: within eta, admitted
    assert gate.finished("c", 0)
    # e finishes before d: served by 1
    assert gate.finished("e", 1)
    assert gate.batch() == ["c", "e"]  # in the order they finished
    gate.updated()  # v = 2
    # d, dispatched at v = 0 and overtaken, finishes now: 0 < 2 - 1, discarded and counted
    assert not gate.finished("d", 0)
    assert (gate.discarded, gate.discarded_now) == (1, 1)
    assert gate.finished("f", 1)  # served by 1 at v = 2: lag 1, admitted
    assert gate.batch() == ["f"]
    gate.updated()
    assert gate.discarded_now == 0 and gate.discarded == 1
    _bounded(gate)


def test_a_group_spanning_a_weight_swap_is_judged_by_its_oldest_decision():
    # members served by v and v + 1 (the swap came mid-episode): oldest is v
    group = _group([0, 0, 1], [1, 1, 1])
    assert oldest_version(group) == 0
    assert admissible(0, version=1, max_staleness=1)  # 1 version old: in
    assert not admissible(0, version=2, max_staleness=1)  # 2 versions old: out
    assert admissible(0, version=2, max_staleness=2)
    gate = StalenessGate(1, 1, version=1)
    gate.dispatched("g")
    assert gate.finished("g", oldest_version(group))
    gate2 = StalenessGate(1, 1, version=2)
    gate2.dispatched("g")
    assert not gate2.finished("g", oldest_version(group)) and gate2.discarded == 1


def test_versions_are_the_served_ones_not_the_arrival_version():
    # dispatched at v = 0, but the servers had swapped to 1 before its first decision: at
    # v = 2 with eta 1 it is admitted, although the learner was at 0 when it started
    gate = StalenessGate(1, 1)
    gate.dispatched("late")
    gate.updated()
    gate.updated()
    assert gate.finished("late", oldest_version(_group([1, 2], [1])))
    # and one that arrives at v = 1 from version 0 decisions is 1 old, not 0
    assert staleness_metrics(_group([0, 1]), version=1)[0]["staleness_max"] == 1.0


def test_a_buffered_group_made_stale_by_an_update_is_discarded_at_the_next_batch():
    gate = StalenessGate(1, 1)
    gate.updated()  # v = 1
    for j in ("x", "y"):
        gate.dispatched(j)
        assert gate.finished(j, 0)  # lag 1: admitted to the buffer
    assert gate.batch() == ["x"]  # B = 1: y waits
    gate.updated()  # v = 2: y is now 2 versions old
    assert gate.batch() == [] and gate.buffered == 0
    assert (gate.discarded, gate.discarded_now) == (1, 1)


def test_eta_zero_is_the_synchronous_loop():
    # B groups dispatched, none more until the update trains them; every finished group is
    # admitted, even one a lagging server served by v - 1 (today it is trained, and its lag
    # is the learner's version_lag)
    gate = StalenessGate(max_staleness=0, batch_groups=3)
    for it in range(4):
        jobs = [f"it{it}-{k}" for k in range(3)]
        for j in jobs:
            gate.dispatched(j)
        assert not gate.can_dispatch()
        for k, j in enumerate(reversed(jobs)):
            assert gate.finished(j, max(it - (k == 0), 0))
            assert not gate.can_dispatch()  # finishing frees no room before the update
        assert gate.batch() == list(reversed(jobs))
        gate.updated()
        assert gate.capacity() == 3
    assert gate.discarded == 0 and gate.version == 4


def test_lost_and_rejected_groups_free_their_room():
    gate = StalenessGate(0, 2)
    gate.dispatched("a")
    gate.dispatched("b")
    gate.lost("a")  # the dispatcher dropped it
    assert gate.capacity() == 1
    assert gate.finished("b", 0)
    gate.rejected("b")  # zero variance under refill: not trained
    assert gate.capacity() == 2 and gate.batch() == []
    with pytest.raises(KeyError, match="not running"):
        gate.finished("a", 0)
    gate.dispatched("c")
    with pytest.raises(ValueError, match="already dispatched"):
        gate.dispatched("c")
    with pytest.raises(ValueError, match="max_staleness"):
        StalenessGate(-1, 2)


@pytest.mark.parametrize("eta", [0, 1, 2, 3])
def test_random_schedules_keep_the_bound_and_lose_nothing(eta: int):
    # workers of random speed, an update whenever B groups are buffered; every group is
    # served by the version current when its first decision ran (a server lagging the
    # learner by 0 or 1 versions). Invariants after every event: running + buffered within
    # (eta + 1) B; a trained group's oldest decision within eta of the update's version;
    # every dispatched group accounted for once (trained, discarded, running, buffered).
    rng = np.random.default_rng(eta)
    b = 3
    gate = StalenessGate(eta, b)
    served: dict[str, int] = {}
    running: list[str] = []
    trained = n = 0
    for _ in range(600):
        while gate.can_dispatch():
            j = f"g{n}"
            n += 1
            gate.dispatched(j)
            served[j] = max(0, gate.version - int(rng.integers(0, 2)))
            running.append(j)
        _bounded(gate)
        done = running.pop(int(rng.integers(0, len(running))))  # any running one finishes
        gate.finished(done, served[done])
        if gate.buffered >= b:
            batch = gate.batch()
            for j in batch:
                assert admissible(served[j], gate.version, eta)
                if eta:
                    assert served[j] >= gate.version - eta
            trained += len(batch)
            gate.updated()
        _bounded(gate)
    assert trained + gate.discarded + gate.running + gate.buffered == n
    assert gate.version >= 100  # the schedule did run updates
    if eta == 0:
        assert gate.discarded == 0


def test_staleness_metrics_hand_computed():
    # at version 3: lags (0, 0, 1) and (2, 0) -> mean 3 / 5, max 2, histogram [3, 1, 1]
    trained = _group([3, 3, 2], [1, 3])
    stats = {"behaviour_weight_mean": 0.9, "behaviour_weight_max": 2.5, "loss": 1.0}
    flat, hist = staleness_metrics(trained, 3, discarded=2, update_stats=stats)
    assert flat == {
        "staleness_mean": pytest.approx(0.6),
        "staleness_max": 2.0,
        "stale_groups_discarded": 2.0,
        "behaviour_weight_mean": 0.9,
        "behaviour_weight_max": 2.5,
    }
    assert hist == [3, 1, 1]
    assert all(isinstance(v, float) for v in flat.values())
    assert staleness_metrics([], 5) == (
        {"staleness_mean": 0.0, "staleness_max": 0.0, "stale_groups_discarded": 0.0},
        [],
    )
    with pytest.raises(ValueError, match="policy_versions"):
        staleness_metrics(_group([4]), 3)


def test_the_update_in_progress_holds_its_room_until_it_is_done():
    # eta 1, B 2: a, b go to the update at v = 0; until it is done they still count, so c, d
    # (served by 0) plus nothing new fill the bound: no group starts at v = 0 that only the
    # update at v = 2 could take (it would be 2 versions old there)
    gate = StalenessGate(max_staleness=1, batch_groups=2)
    for j in "abcd":
        gate.dispatched(j)
    gate.finished("a", 0)
    gate.finished("b", 0)
    assert gate.batch() == ["a", "b"] and gate.training == 2
    assert gate.capacity() == 0  # the update at v = 0 is still running
    gate.finished("c", 0)
    gate.finished("d", 0)
    assert gate.capacity() == 0
    gate.updated()
    assert gate.training == 0 and gate.capacity() == 2
