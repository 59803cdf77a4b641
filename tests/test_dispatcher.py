"""Scene-hash routing, re-dispatch on worker loss, timeout or failure, duplicate suppression."""

import numpy as np
import pytest

from learner.grpo.dispatcher import Dispatcher, rendezvous_owner
from rl_service.net.messages import JobFailure, RolloutJob, RolloutResult


def _job(seed: int, scene: str, g: int = 4, it: int = 0) -> RolloutJob:
    return RolloutJob(
        job_id=f"j{it}-{seed}",
        iteration=it,
        seed=seed,
        task="vln",
        scene_id=scene,
        scene_hash=f"h-{scene}",
        group_size=g,
        group_indices=tuple(range(g)),
        policy_version=0,
        prefix_len=3,
        sample=True,
    )


def _result(job: RolloutJob, g: int, worker: str = "w") -> RolloutResult:
    t = 2
    return RolloutResult(
        job_id=job.job_id,
        iteration=job.iteration,
        seed=job.seed,
        group_index=g,
        worker_id=worker,
        task=job.task,
        scene_hash=job.scene_hash,
        instruction="go",
        tokens=np.zeros((t, 5), np.int32),
        logprobs=np.zeros((t, 5), np.float32),
        policy_versions=np.zeros(t, np.int64),
        events=np.zeros(t, np.uint8),
        frames=np.zeros((t, 4, 4, 3), np.uint8),
        metrics={},
        reward=1.0,
        reward_terms={},
        success=True,
    )


def test_rendezvous_is_stable_and_moves_only_the_lost_workers_scenes():
    workers = {"w0", "w1", "w2", "w3"}
    scenes = [f"scene{i}" for i in range(200)]
    before = {s: rendezvous_owner(s, workers) for s in scenes}
    assert len(set(before.values())) == 4  # spread over all workers
    after = {s: rendezvous_owner(s, workers - {"w2"}) for s in scenes}
    moved = [s for s in scenes if before[s] != after[s]]
    assert moved and all(before[s] == "w2" for s in moved)
    assert rendezvous_owner("x", ["b", "a"]) == rendezvous_owner("x", ["a", "b"])


def test_all_group_members_of_a_seed_go_to_one_worker_and_duplicates_are_ignored():
    d = Dispatcher()
    d.worker_joined("w0")
    d.worker_joined("w1")
    jobs = [_job(s, f"sc{s}") for s in range(6)]
    sent = d.submit(jobs)
    assert [a.worker for a in sent] == [rendezvous_owner(j.scene_hash, {"w0", "w1"}) for j in jobs]
    assert d.outstanding == 24
    assert d.on_result(_result(jobs[0], 1)) is True
    assert d.on_result(_result(jobs[0], 1)) is False and d.duplicates == 1
    assert d.outstanding == 23


def test_worker_loss_redispatches_only_missing_members():
    d = Dispatcher()
    for w in ("w0", "w1"):
        d.worker_joined(w)
    jobs = [_job(s, f"sc{s}") for s in range(8)]
    d.submit(jobs)
    victim = d.owner_of(jobs[0].job_id)
    d.on_result(_result(jobs[0], 0))
    again = d.worker_lost(victim)
    assert again and all(a.worker != victim for a in again)
    first = next(a for a in again if a.job.job_id == jobs[0].job_id)
    assert first.job.group_indices == (1, 2, 3)  # member 0 already returned
    # a late result from the dead worker still counts once; the re-run's copy is then ignored
    assert d.on_result(_result(jobs[0], 1, victim)) is True
    assert d.on_result(_result(jobs[0], 1, "other")) is False


def test_timeouts_and_no_worker_at_all():
    now = [0.0]
    d = Dispatcher(timeout_s=10.0, clock=lambda: now[0])
    sent = d.submit([_job(1, "a")])
    assert sent[0].worker == ""  # nobody alive yet: waits
    assert [a.worker for a in d.worker_joined("w9")] == ["w9"]
    now[0] = 11.0
    late = d.check_timeouts()
    assert len(late) == 1 and d.redispatches == 1
    for g in range(4):
        d.on_result(_result(late[0].job, g))
    assert d.outstanding == 0 and d.check_timeouts() == []


def _failure(job: RolloutJob, worker: str, error: str = "boom") -> JobFailure:
    return JobFailure(job.job_id, job.iteration, job.seed, worker, error)


def test_a_failed_job_moves_to_another_worker_and_is_dropped_after_max_attempts():
    d = Dispatcher(max_attempts=3)
    for w in ("w0", "w1", "w2"):
        d.worker_joined(w)
    job, other = _job(1, "a"), _job(2, "b")
    d.submit([job, other])
    first = d.owner_of(job.job_id)
    d.on_result(_result(job, 0, first))
    again = d.on_failure(_failure(job, first, "scene 'a': unknown"))
    assert len(again) == 1 and again[0].worker != first
    assert again[0].job.group_indices == (1, 2, 3)  # only the members still missing
    assert d.on_failure(_failure(job, first, "late copy")) == []  # stale attempt: ignored
    second = again[0].worker
    third = d.on_failure(_failure(job, second, "tokenizer mismatch"))
    assert [a.worker for a in third] == list({"w0", "w1", "w2"} - {first, second})
    assert d.on_failure(_failure(job, third[0].worker, "boom")) == []  # third failure: dropped
    drop = d.dropped[job.job_id]
    assert drop.reported and drop.job.group_indices == (1, 2, 3)
    assert "3 failed attempts" in drop.reason and "tokenizer mismatch" in drop.reason
    assert first in drop.reason and "scene 'a': unknown" in drop.reason
    assert d.failures == 3 and d.outstanding == 4  # only the other job is left
    assert d.on_failure(_failure(job, third[0].worker)) == []  # dropped: nothing to do
    assert d.on_result(_result(job, 1, "w0")) is False  # a result of a dropped job is ignored


def test_one_worker_gets_the_retry_itself_and_timeouts_count_as_failed_attempts():
    now = [0.0]
    d = Dispatcher(timeout_s=10.0, clock=lambda: now[0], max_attempts=2)
    d.worker_joined("w0")
    job = _job(1, "a")
    d.submit([job])
    assert [a.worker for a in d.on_failure(_failure(job, "w0"))] == ["w0"]  # nobody else
    now[0] = 11.0
    assert d.check_timeouts() == []  # second failed attempt: dropped
    drop = d.dropped[job.job_id]
    assert drop.reported and "no result within 10 s" in drop.reason
    assert d.outstanding == 0

    d = Dispatcher(timeout_s=10.0, clock=lambda: now[0], max_attempts=2)
    d.worker_joined("w0")
    d.submit([job])
    now[0] = 22.0
    assert len(d.check_timeouts()) == 1
    now[0] = 33.0
    assert d.check_timeouts() == [] and d.dropped[job.job_id].reported is False


def test_a_vanished_worker_does_not_count_against_the_job():
    d = Dispatcher(max_attempts=1)
    for w in ("w0", "w1", "w2"):
        d.worker_joined(w)
    job = _job(1, "a")
    d.submit([job])
    for _ in range(2):
        assert len(d.worker_lost(d.owner_of(job.job_id))) == 1
    assert not d.dropped and d.outstanding == 4
    with pytest.raises(ValueError, match="max_attempts"):
        Dispatcher(max_attempts=0)


def test_waiting_jobs_are_routed_over_every_worker_that_joins_together():
    d = Dispatcher()
    jobs = [_job(s, f"sc{s}") for s in range(8)]
    assert {a.worker for a in d.submit(jobs)} == {""}  # nobody alive yet
    sent = d.worker_joined("w0", "w1")
    assert {a.job.job_id: a.worker for a in sent} == {
        j.job_id: rendezvous_owner(j.scene_hash, {"w0", "w1"}) for j in jobs
    }
    assert {a.worker for a in sent} == {"w0", "w1"}


def _caused(job: RolloutJob, worker: str, cause: str, error: str = "boom") -> JobFailure:
    return JobFailure(job.job_id, job.iteration, job.seed, worker, error, cause)


def test_infrastructure_failures_wait_with_backoff_and_are_never_attempts():
    now = [0.0]
    d = Dispatcher(
        timeout_s=100.0, clock=lambda: now[0], max_attempts=1, infra_backoff_s=2.0,
        infra_backoff_max_s=5.0, max_infra_retries=4,
    )  # fmt: skip
    d.worker_joined("w0")
    job = _job(1, "a")
    d.submit([job])
    waits = []
    for _ in range(4):  # an outage: every attempt fails on the inference server
        assert d.on_failure(_caused(job, "w0", "infra", "no announced inference server")) == []
        assert d.backing_off == 1 and d.owner_of(job.job_id) == ""
        assert d.worker_joined("w1") == []  # a newcomer does not cut the backoff short
        d.workers.discard("w1")
        t0 = now[0]
        while not (sent := d.check_timeouts()):
            now[0] += 0.5
        waits.append(now[0] - t0)
        assert [a.worker for a in sent] == ["w0"]  # back to the scene's owner: not avoided
    assert waits == [2.0, 4.0, 5.0, 5.0]  # doubled, capped at infra_backoff_max_s
    assert not d.dropped and d.failures == 0 and d.infra_failures == 4
    d.on_failure(_caused(job, "w0", "infra"))  # the fifth: over max_infra_retries
    drop = d.dropped[job.job_id]
    assert not drop.reported and "5 infrastructure failures (never the seed's)" in drop.reason


def test_only_a_seed_failure_makes_a_dropped_job_reported():
    for cause, reported in (("seed", True), ("worker", False)):
        d = Dispatcher(max_attempts=1)
        d.worker_joined("w0")
        job = _job(1, "a")
        d.submit([job])
        assert d.on_failure(_caused(job, "w0", cause)) == []
        assert d.dropped[job.job_id].reported is reported and d.failures == 1


def test_a_timeout_while_no_server_was_up_is_an_infrastructure_retry():
    now = [0.0]
    d = Dispatcher(timeout_s=10.0, clock=lambda: now[0], max_attempts=1, infra_backoff_s=1.0)
    d.worker_joined("w0")
    job = _job(1, "a")
    d.submit([job])
    d.servers_up(True)
    now[0] = 5.0
    d.servers_up(False)  # the server went down while the job ran
    now[0] = 11.0
    d.servers_up(True)
    assert d.check_timeouts() == [] and not d.dropped and d.infra_failures == 1
    now[0] = 12.5
    (again,) = d.check_timeouts()
    now[0] = 30.0  # this time the servers stayed up: a failed attempt, dropped (max 1)
    assert d.check_timeouts() == [] and d.dropped[job.job_id].reported is False
    assert "no result within 10 s" in d.dropped[job.job_id].reason


def test_a_job_without_any_worker_waits_without_using_its_attempts():
    now = [0.0]
    d = Dispatcher(timeout_s=10.0, clock=lambda: now[0], max_attempts=1)
    job = _job(1, "a")
    d.submit([job])
    for t in (11.0, 22.0, 33.0):
        now[0] = t
        assert d.check_timeouts() == []
    assert not d.dropped and d.infra_waits == 3
    assert [a.worker for a in d.worker_joined("w0")] == ["w0"]


def _remembered(d: Dispatcher) -> dict[str, int]:
    """Sizes of the dispatcher's non-empty tables (what it keeps between calls)."""
    return {k: len(v) for k, v in vars(d).items() if isinstance(v, (dict, set, list)) and v}


def test_a_long_lived_dispatcher_remembers_only_the_jobs_in_flight():
    # the asynchronous loop keeps one dispatcher for a whole start: 3000 jobs of 2 members,
    # two in flight at a time, one seed failure among them; duplicates of a member arrive
    # while its job is in flight and after it finished: both refused
    d = Dispatcher(max_attempts=3)
    d.worker_joined("w0")
    jobs = [_job(s, f"sc{s % 7}", g=2, it=s) for s in range(3000)]
    d.submit(jobs[:2])
    most = 0
    for i, job in enumerate(jobs):
        if i == 10:  # a reported seed failure, then the job runs again and finishes
            d.on_failure(JobFailure(job.job_id, job.iteration, job.seed, "w0", "boom", "seed"))
        assert d.on_result(_result(job, 0)) is True
        assert d.on_result(_result(job, 0)) is False  # in flight: member 0 is done
        assert d.on_result(_result(job, 1)) is True
        assert d.on_result(_result(job, 1)) is False  # the job finished
        if i + 2 < len(jobs):
            d.submit([jobs[i + 2]])
        most = max(most, max(_remembered(d).values()))
    assert d.duplicates == 2 * len(jobs) and d.outstanding == 0 and d.failures == 1
    assert most <= 2  # two jobs in flight (and one worker), at every point
    assert _remembered(d) == {"workers": 1}  # nothing left of the 3000 jobs
    assert d.on_result(_result(jobs[0], 0)) is False  # the first job's late duplicate
