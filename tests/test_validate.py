"""Results from the network are checked against their job before the trainer sees them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from learner.grpo.dispatcher import Dispatcher
from learner.grpo.validate import check_result
from rl_service.config import load_config
from rl_service.net.messages import RolloutJob, RolloutResult
from rl_service.tokens.vocab import Vocabulary

CFG = load_config(None, [])
VOCAB = Vocabulary.from_config(CFG.tokens)
JOB = RolloutJob(
    job_id="it0-0-7", iteration=0, seed=7, task="vln", scene_id="house-train-0001",
    scene_hash="h", group_size=2, group_indices=(0, 1), policy_version=0, prefix_len=3,
    sample=True,
)  # fmt: skip


def _result(**change) -> RolloutResult:
    t = 3
    tokens = np.array(
        [[VOCAB.token(f, 1) for f in ("apos", "opos", "act_L0", "act_L1", "act_L2")]] * t,
        np.int32,
    )
    base = dict(
        job_id=JOB.job_id, iteration=0, seed=7, group_index=1, worker_id="w0", task="vln",
        scene_hash="h", instruction="go", tokens=tokens,
        logprobs=np.full((t, 5), -2.0, np.float32), policy_versions=np.zeros(t, np.int64),
        events=np.zeros(t, np.uint8), frames=np.zeros((t, 96, 96, 3), np.uint8), metrics={},
        reward=0.5, reward_terms={}, success=False,
    )  # fmt: skip
    return RolloutResult(**{**base, **change})


def _check(r):
    return check_result(r, JOB, VOCAB, (96, 96), CFG.sim.max_steps)


def test_a_good_result_passes():
    assert _check(_result()) is None


@pytest.mark.parametrize(
    "change, says",
    [
        ({"seed": 8}, "not the job's"),
        ({"group_index": 5}, "group_index 5"),
        ({"frames": np.zeros((3, 64, 64, 3), np.uint8)}, "frames of [64, 64]"),
    ],
)
def test_results_that_are_not_the_jobs_episode(change, says):
    assert says in _check(_result(**change))


def test_out_of_family_token_and_absurd_logprob_are_named():
    r = _result()
    bad = r.tokens.copy()
    bad[1, 2] = VOCAB.size + 5  # an id past the LM head: once an IndexError in the trainer
    assert "position 2 is not a act_L0 token" in _check(dataclasses.replace(r, tokens=bad))
    swapped = r.tokens.copy()
    swapped[0, 0] = VOCAB.token("opos", 1)  # an opos token in the apos slot
    assert "position 0 is not a apos token" in _check(dataclasses.replace(r, tokens=swapped))
    lp = r.logprobs.copy()
    lp[2, 1] = -1e30  # finite, but the importance ratio overflows
    assert "below -60" in _check(dataclasses.replace(r, logprobs=lp))
    short = r.tokens.copy()
    short[:, 4] = -1
    lp0 = r.logprobs.copy()
    lp0[:, 4] = 0
    msg = _check(dataclasses.replace(r, tokens=short, logprobs=lp0))
    assert "prefix_len 3" in msg


def test_an_invalid_result_is_a_failed_attempt_not_a_quarantine():
    d = Dispatcher(timeout_s=60, max_attempts=2)
    d.worker_joined("w0", "w1")
    (a,) = d.submit([JOB])
    owner = a.worker
    r = _result(worker_id=owner)
    again = d.on_invalid(r, "bad tokens")
    assert len(again) == 1 and again[0].worker != owner and d.invalid == 1
    assert d.on_invalid(_result(worker_id=owner), "stale: another worker has the job") == []
    d.on_invalid(_result(worker_id=again[0].worker), "bad again")
    (dropped,) = d.dropped.values()
    assert not dropped.reported and "invalid result: bad again" in dropped.reason


def test_trainer_skips_a_non_finite_update():
    import torch

    from learner.grpo.trainer import GRPOTrainer
    from rl_service.policy import NavVLM, TorchPolicy

    def tiny():
        torch.manual_seed(0)
        return TorchPolicy(NavVLM.from_preset("tiny", VOCAB.size), VOCAB, CFG.history)

    trainer = GRPOTrainer(tiny(), tiny(), CFG.learner.grpo)
    before = [p.detach().clone() for p in trainer.policy.model.parameters()]
    lp = np.full((3, 5), -2.0, np.float32)
    lp[0, 0] = -1e30  # past validation (a bug): the ratio is inf, the loss non-finite
    rs = [_result(group_index=0, reward=0.0, logprobs=lp), _result(group_index=1, reward=1.0)]
    stats = trainer.update(rs)
    assert stats["update_skipped"] == 1.0 and "non-finite" in stats["skip_reason"]
    for a, b in zip(before, trainer.policy.model.parameters(), strict=True):
        assert torch.equal(a, b)
