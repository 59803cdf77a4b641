"""Whose fault a failed job is: the worker's run_job attributes each failure to its cause.

Only a failure of the seed itself (the simulator on that seed) may quarantine it; inference
trouble is the infrastructure's, an oversized job or another codebook the worker's.
"""

import numpy as np
import pytest

from rl_service.config import load_config
from rl_service.net.messages import InferenceReply, RolloutJob
from rl_service.tokens.motion import synthetic_chunks
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import Decision, Vocabulary
from sim_worker.worker import JobError, run_job
from tests.fakes import FakeSceneSimulator

CFG = load_config(None, ["rvq.codebook_size=16", "tokens.codebook_size=16"])
VOCAB = Vocabulary.from_config(CFG.tokens)


@pytest.fixture(scope="module")
def tokenizer():
    return RVQTokenizer.fit(synthetic_chunks(500), codebook_size=16, iters=2, refine_rounds=0)


def _job(group=2, members=None, scene="s0", codebook="") -> RolloutJob:
    return RolloutJob(
        job_id="j1", iteration=0, seed=3, task="vln", scene_id=scene, scene_hash="h",
        group_size=group, group_indices=tuple(members or range(group)), policy_version=0,
        prefix_len=3, sample=True, codebook_hash=codebook,
    )  # fmt: skip


def _stop_reply(req) -> InferenceReply:
    n = len(req.episode_ids)
    stop = VOCAB.reserved("stop")
    row = VOCAB.encode_decision(Decision(stop, stop, (0, 0, 0))).astype(np.int32)
    tokens = np.tile(row[None], (n, 1))
    return InferenceReply(req.request_id, 4, tokens, np.full((n, 5), -0.5, np.float32), "")


class BrokenScene(FakeSceneSimulator):
    def load_scene(self, scene_id):
        raise KeyError(f"scene id: expected a known scene, got {scene_id!r}")


class BrokenStep(FakeSceneSimulator):
    def execute(self, waypoints, stop):
        raise RuntimeError("MuJoCo: simulation unstable")


def _run(job, tokenizer, infer=_stop_reply, sim=FakeSceneSimulator, max_group=16):
    return run_job(job, [sim()], infer, tokenizer, VOCAB, "w0", make_sim=sim, max_group=max_group)


def test_a_good_job_runs(tokenizer):
    results = _run(_job(), tokenizer)
    assert [r.group_index for r in results] == [0, 1] and all(
        r.tokens.shape[0] == 1 for r in results
    )


@pytest.mark.parametrize(
    "case, cause, text",
    [
        ("oversized group", "worker", "fleet.max_group_size = 4"),
        ("too many members", "worker", "fleet.max_group_size = 4"),
        ("other codebook", "worker", "RVQ codebook hash"),
        ("unknown scene", "seed", "scene id: expected a known scene"),
        ("simulator error", "seed", "simulation unstable"),
        ("no server", "infra", "no announced inference server"),
        ("error reply", "infra", "inference server refused the request"),
    ],
)
def test_each_failure_names_whose_fault_it_is(tokenizer, case, cause, text):
    job, infer, sim = _job(), _stop_reply, FakeSceneSimulator
    if case == "oversized group":
        job = _job(group=64, members=[0])
    elif case == "too many members":
        job = _job(group=6)
    elif case == "other codebook":
        job = _job(codebook="ab" * 32)
    elif case == "unknown scene":
        sim = BrokenScene
    elif case == "simulator error":
        sim = BrokenStep
    elif case == "no server":

        def infer(req):
            raise TimeoutError("no announced inference server within 60 s")

    elif case == "error reply":

        def infer(req):
            return InferenceReply.failure(req.request_id, "InferenceRequest.frames: expected")

    with pytest.raises(JobError) as err:
        _run(job, tokenizer, infer, sim, max_group=4)
    assert err.value.cause == cause and text in str(err.value)
