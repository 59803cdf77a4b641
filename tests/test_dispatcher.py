"""Scene-hash routing, re-dispatch on worker loss or timeout, duplicate suppression."""

import numpy as np

from learner.dispatcher import Dispatcher, rendezvous_owner
from rl_service.messages import RolloutJob, RolloutResult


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
