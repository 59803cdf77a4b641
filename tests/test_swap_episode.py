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
import torch

from inference_server.service import InferenceService
from learner.grpo.trainer import GRPOTrainer
from rl_service.config import load_config
from rl_service.net.messages import InferenceReply, InferenceRequest, RolloutResult, decode, encode
from rl_service.net.weights import split_weights
from rl_service.policy import NavVLM, TorchPolicy
from rl_service.tokens.vocab import Vocabulary
from tests.fakes import LEARNER

SETS = ["policy.preset=tiny", "rvq.codebook_size=16", "tokens.codebook_size=16"]
T, SWAP = 6, 3  # decisions; the first one served by the new weights


def _policy(cfg):
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(0)
    return TorchPolicy(NavVLM.from_preset("tiny", vocab.size), vocab, cfg.history)


def _moved(policy, seed: int):
    """A copy with every float tensor moved (vision encoder included): the next version."""
    out = copy.deepcopy(policy)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in out.model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return out


def _send(service, policy, version: int) -> None:
    from safetensors.torch import save

    state = {k: v.detach().clone().contiguous() for k, v in policy.model.state_dict().items()}
    chunks = split_weights(save(state), version, LEARNER, chunk_bytes=2**16, run_id="r", epoch=0)
    assert [service.offer_weights(c) for c in chunks][-1]
    assert service.apply_pending_weights()  # the server calls it between batches


def test_an_episode_served_by_two_versions_is_rescored_exactly():
    cfg = load_config(None, SETS)
    v1 = _policy(cfg)
    v1.policy_version = 1
    v2 = _moved(v1, 1)
    v2.policy_version = 2
    served = copy.deepcopy(v1)
    service = InferenceService(served, LEARNER.verifier, seed=3)
    service.follow("r", 0)
    h, w, _ = served.frame_shape
    frames = np.random.default_rng(0).integers(0, 256, (T, h, w, 3), dtype=np.uint8)
    tokens, lps, versions = [], [], []
    for t in range(T):
        if t == SWAP:
            _send(service, v2, 2)
        req = InferenceRequest(
            request_id=f"q{t}",
            worker_id="w0",
            episode_ids=("ep",),
            step_index=np.array([t], np.int32),
            frames=frames[t : t + 1],
            instructions=("go to the sofa",),
            prefix_len=3,
            sample=True,
            finished_episodes=(),
        )
        (reply,) = [decode(r, InferenceReply) for r in service.handle([encode(req)])]
        assert not reply.error, reply.error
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
