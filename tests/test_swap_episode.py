"""An episode that spans a weight swap is re-scored exactly by the learner.

An in-process :class:`InferenceService` serves one episode with sampling: decisions 0..2 by
version 1, then signed weights of version 2 arrive and are swapped in between batches, and
decisions 3..5 are served by version 2. The frame cache then holds frames the old vision
encoder made; the service encodes them again with the new weights, so every decision's
recorded log-probs are those the learner computes (:meth:`GRPOTrainer._proximal`, the same
scoring as the update's) with the weights of the version the decision records.
"""

import copy

import numpy as np

from inference_server.service import InferenceService
from learner.grpo.trainer import GRPOTrainer
from rl_service.config import load_config
from rl_service.net.messages import RolloutResult
from tests.fakes import LEARNER
from tests.fleet import tiny_policy
from tests.weights_helpers import SETS, moved, offer, serve_step

T, SWAP = 6, 3  # decisions; the first one served by the new weights


def test_an_episode_served_by_two_versions_is_rescored_exactly():
    cfg = load_config(None, SETS)
    v1 = tiny_policy(cfg)
    v1.policy_version = 1
    v2 = moved(v1, 1)  # every tensor, the vision encoder's included
    v2.policy_version = 2
    served = copy.deepcopy(v1)
    service = InferenceService(served, LEARNER.verifier, seed=3)
    service.follow("r", 0)
    h, w, _ = served.frame_shape
    frames = np.random.default_rng(0).integers(0, 256, (T, h, w, 3), dtype=np.uint8)
    tokens, lps, versions = [], [], []
    for t in range(T):
        if t == SWAP:
            assert offer(service, v2, 2)  # swapped in between batches, as the server does
        reply = serve_step(service, t, frames)
        tokens.append(reply.tokens[0])
        lps.append(reply.logprobs[0])
        versions.append(reply.policy_version)
    assert versions == [1] * SWAP + [2] * (T - SWAP)
    assert service.stats.frames_reencoded > 0  # the history of version 1's encoder, again
    result = RolloutResult(
        job_id="e0s1-it0-0-7",
        iteration=0,
        seed=7,
        group_index=0,
        worker_id="w0",
        task="objectnav",
        scene_hash="0" * 16,
        instruction="go to the sofa",
        tokens=np.stack(tokens).astype(np.int32),  # [T, 5]
        logprobs=np.stack(lps).astype(np.float32),  # [T, 5]
        policy_versions=np.asarray(versions, np.int64),  # [T]
        events=np.zeros(T, np.uint8),
        frames=frames,
        metrics={},
        reward=0.0,
        reward_terms={},
        success=False,
    )
    for version, pol in ((1, v1), (2, v2)):
        trainer = GRPOTrainer(pol, copy.deepcopy(pol), cfg.learner.grpo, 0, 1.0)
        steps = np.flatnonzero(result.policy_versions == version)
        rescored = trainer._proximal(result, steps).numpy()  # [n, 5]
        np.testing.assert_allclose(rescored, result.logprobs[steps], atol=2e-4)
    # the control: scored by the other version, the decisions after the swap do not match
    other = GRPOTrainer(v1, copy.deepcopy(v1), cfg.learner.grpo, 0, 1.0)
    late = np.arange(SWAP, T)
    assert np.abs(other._proximal(result, late).numpy() - result.logprobs[late]).max() > 1e-3
