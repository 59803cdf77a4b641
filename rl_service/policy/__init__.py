"""Policies behind one protocol (:class:`rl_service.interfaces.PolicyBackend`).

Call sequence::

    policy = TorchPolicy(model, vocab, cfg.history)          # or load_any(checkpoint)
    feats = policy.encode_frames(frames)                      # [N, P, d], cached per episode
    ctx = policy.context([EpisodeInput(instruction, feats_of_episode), ...])
    tokens, behaviour_lp = policy.sample(ctx, n_tokens=5)     # constrained decoding
    new_lp = policy.logprobs(ctx, tokens)                     # teacher forcing (learner)

Submodules: :mod:`.meta` (checkpoint sidecars, torch-free), :mod:`.decoding` (the
per-position choice of constrained decoding), :mod:`.history`, :mod:`.backend`
(``TorchPolicy``), :mod:`.store` (either backend's checkpoints and weights), :mod:`.navvlm`
(the built-in model), :mod:`.hf` (Hugging Face).

The names below are re-exported lazily (PEP 562): importing this package, or a torch-free
submodule such as :mod:`.meta`, loads no torch; ``from rl_service.policy import TorchPolicy``
loads the module that defines it on first use.

Offers:
    PolicyBackend (Protocol), TorchPolicy, EpisodeInput, Context, NavVLM, save_policy,
    load_policy, check_codebook, codebook_hash; for either backend (``policy.backend``:
    navvlm or hf): load_any, save_any, checkpoint_kind, checkpoint_exists,
    checkpoint_codebook, is_hf, publishable, published_layout, apply_published,
    trainable_parameters, prepare_for_rl, rl_reference.
"""

from __future__ import annotations

import importlib
from typing import Any

# name -> the module that defines it
_EXPORTS = {
    "PolicyBackend": "rl_service.interfaces",
    "Context": "rl_service.policy.backend",
    "EpisodeInput": "rl_service.policy.backend",
    "TorchPolicy": "rl_service.policy.backend",
    "NavVLM": "rl_service.policy.navvlm.model",
    "load_policy": "rl_service.policy.navvlm.checkpoint",
    "save_policy": "rl_service.policy.navvlm.checkpoint",
    "check_codebook": "rl_service.policy.meta",
    "checkpoint_codebook": "rl_service.policy.meta",
    "checkpoint_exists": "rl_service.policy.meta",
    "checkpoint_kind": "rl_service.policy.meta",
    "codebook_hash": "rl_service.policy.meta",
    "apply_published": "rl_service.policy.store",
    "is_hf": "rl_service.policy.store",
    "load_any": "rl_service.policy.store",
    "prepare_for_rl": "rl_service.policy.store",
    "publishable": "rl_service.policy.store",
    "published_layout": "rl_service.policy.store",
    "rl_reference": "rl_service.policy.store",
    "save_any": "rl_service.policy.store",
    "trainable_parameters": "rl_service.policy.store",
}

__all__ = sorted(_EXPORTS)  # the names of the table above


def __getattr__(name: str) -> Any:
    """Load a re-exported name from its module on first use (PEP 562)."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The module's names, the lazy re-exports included."""
    return sorted(set(globals()) | set(_EXPORTS))
