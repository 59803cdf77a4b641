"""Signed weight updates and one-episode requests for in-process inference-service tests.

:func:`chunks` signs a policy's whole state as the learner's chunks of a version (key
:data:`tests.fakes.LEARNER`); :func:`offer` feeds them to an
:class:`~inference_server.service.InferenceService` and swaps them in as the server does
between batches; :func:`moved` is the next version of a policy (its tensors moved by seeded
noise); :func:`serve_step` serves one sampled decision of the episode ``ep``. Used by
tests/test_server_weights.py and tests/test_swap_episode.py.

Offers:
    SETS, chunks, offer, moved, serve_step.
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from rl_service.net.messages import InferenceReply, InferenceRequest, decode, encode
from rl_service.net.weights import split_weights
from tests.fakes import LEARNER

__all__ = ["SETS", "chunks", "moved", "offer", "serve_step"]

SETS = ["policy.preset=tiny", "rvq.codebook_size=16", "tokens.codebook_size=16"]
"""The tiny policy's settings."""


def chunks(policy, version: int, run: str = "r", epoch: int = 0) -> list:
    """The learner's signed chunks (64 KiB) of ``policy``'s whole state as ``version``."""
    from safetensors.torch import save

    state = {k: v.detach().clone().contiguous() for k, v in policy.model.state_dict().items()}
    return split_weights(save(state), version, LEARNER, chunk_bytes=2**16, run_id=run, epoch=epoch)


def offer(service, policy, version: int, run: str = "r", epoch: int = 0) -> bool:
    """Offer every chunk of a version, then swap it in; True when it was applied."""
    done = [service.offer_weights(c) for c in chunks(policy, version, run, epoch)]
    return done[-1] and service.apply_pending_weights()


def moved(policy, seed: int, vision: bool | None = None):
    """A copy with float tensors moved by ``0.05 * N(0, 1)`` noise of ``seed``.

    Args:
        policy: The policy copied.
        seed: Seed of the noise.
        vision: True: only the vision encoder's tensors (``vision.*``); False: all the
            others; None: every tensor.
    """
    out = copy.deepcopy(policy)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in out.model.named_parameters():
            if vision is None or name.startswith("vision.") == vision:
                p.add_(0.05 * torch.randn(p.shape, generator=g))
    return out


def serve_step(service, t: int, frames: np.ndarray) -> InferenceReply:
    """Serve decision ``t`` of the episode ``ep`` (sampled, frame ``frames[t]``); its reply.

    Asserts the reply is not an error.
    """
    req = InferenceRequest(
        request_id=f"q{t}",
        worker_id="w0",
        episode_ids=("ep",),
        step_index=np.array([t], np.int32),
        frames=frames[t : t + 1],  # [1, H, W, 3]
        instructions=("go to the sofa",),
        prefix_len=3,
        sample=True,
        finished_episodes=(),
    )
    (reply,) = [decode(r, InferenceReply) for r in service.handle([encode(req)])]
    assert reply.ok, reply.error
    return reply
