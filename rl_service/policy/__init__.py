"""Policies behind one protocol, shared by the inference server and the learner.

Call sequence::

    policy = TorchPolicy(model, vocab, cfg.history)          # or load_any(checkpoint)
    feats = policy.encode_frames(frames)                      # [N, P, d], cached per episode
    ctx = policy.context([EpisodeInput(instruction, feats_of_episode), ...])
    tokens, behaviour_lp = policy.sample(ctx, n_tokens=5)     # constrained decoding
    new_lp = policy.logprobs(ctx, tokens)                     # teacher forcing (learner)

Offers:
    PolicyBackend (Protocol), TorchPolicy, EpisodeInput, Context, NavVLM, save_policy,
    load_policy, check_codebook, codebook_hash; for either backend (``policy.backend``:
    navvlm or hf, :mod:`rl_service.policy.store`): load_any, save_any, checkpoint_kind,
    checkpoint_exists, checkpoint_codebook, publishable, published_layout, apply_published,
    trainable_parameters, prepare_for_rl, rl_reference.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from rl_service.policy.backend import Context, EpisodeInput, TorchPolicy
from rl_service.policy.navvlm.checkpoint import (
    check_codebook,
    codebook_hash,
    load_policy,
    save_policy,
)
from rl_service.policy.navvlm.model import NavVLM
from rl_service.policy.store import (
    apply_published,
    checkpoint_codebook,
    checkpoint_exists,
    checkpoint_kind,
    is_hf,
    load_any,
    prepare_for_rl,
    publishable,
    published_layout,
    rl_reference,
    save_any,
    trainable_parameters,
)
from rl_service.tokens.vocab import Vocabulary

__all__ = [
    "Context",
    "EpisodeInput",
    "NavVLM",
    "PolicyBackend",
    "TorchPolicy",
    "apply_published",
    "check_codebook",
    "checkpoint_codebook",
    "checkpoint_exists",
    "checkpoint_kind",
    "codebook_hash",
    "is_hf",
    "load_any",
    "load_policy",
    "prepare_for_rl",
    "published_layout",
    "publishable",
    "rl_reference",
    "save_any",
    "save_policy",
    "trainable_parameters",
]


@runtime_checkable
class PolicyBackend(Protocol):
    """What the inference server and the learner need from a policy."""

    vocab: Vocabulary
    policy_version: int

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """``(H, W, 3)`` of the frames an inference server admits for this policy."""
        ...

    def needed_steps(self, step: int) -> list[int]:
        """Decision indices whose encoded frames the context of decision ``step`` reads."""
        ...

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Encode frames once; the result is reused for every later decision of the episode."""
        ...

    def context(self, inputs: list[EpisodeInput]) -> Context:
        """Assemble a batch of contexts (instruction, compressed history, current view)."""
        ...

    def sample(
        self,
        ctx: Context,
        n_tokens: int = 5,
        greedy: bool = False,
        generator: torch.Generator | None = None,
        temperature: float = 1.0,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Constrained decoding: token ids and their behaviour log-probs, ``[B, n]`` each.

        Sampling draws from ``softmax(logits / temperature)`` (0: greedy).
        """
        ...

    def logprobs(
        self, ctx: Context, tokens: torch.Tensor, temperature: float = 1.0
    ) -> torch.Tensor:
        """Exact teacher-forced log-probs ``[B, n]`` of given decision tokens at ``temperature``."""
        ...
