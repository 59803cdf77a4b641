"""One entry point for policy checkpoints and weights of either backend.

A checkpoint's kind is read from what is on disk, never from a flag:

- ``NAME.safetensors`` + ``NAME.json`` (format ``navrl-policy-v1``): the built-in ``navvlm``
  policy (:mod:`rl_service.policy.navvlm.checkpoint`);
- a folder holding ``navrl.json`` (format ``navrl-hf-policy-v1``): a Hugging Face policy
  (:mod:`rl_service.policy.hf.checkpoint`).

Anything else is refused with one line that says which of the two was expected. Nothing here
unpickles: both loaders hash the safetensors files against their sidecar first.

Weights travel the same way for both backends: :func:`publishable` is what the learner
publishes (the whole state of a ``navvlm`` model or of an HF model without LoRA; the adapter
tensors only with LoRA), :func:`published_layout` what an update must match name by name,
and :func:`apply_published` puts a checked update in place.

For GRPO with LoRA (:func:`prepare_for_rl`) the reference policy is the base with the
adapters disabled, so the adapters must start at zero on the SFT policy: an SFT checkpoint
that carries adapters has them merged into its base and fresh (zero) adapters added, and the
sidecar's ``lora.reference_base`` marks a policy whose base is that reference (a GRPO
checkpoint), which is then loaded as it is. The learner and every inference server make the
same choice from the same config, so the adapter tensors the learner publishes apply to the
same base everywhere.

The checkpoint's kind, sidecar and digests are read torch-free by
:mod:`rl_service.policy.meta` (``checkpoint_kind``, ``checkpoint_target``,
``checkpoint_exists``, ``checkpoint_meta``, ``checkpoint_codebook``, ``checkpoint_digest``).

Offers:
    load_any, save_any, is_hf, publishable, published_layout, apply_published,
    trainable_parameters, prepare_for_rl, rl_reference, new_policy.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from rl_service.policy.meta import checkpoint_kind, checkpoint_target
from rl_service.policy.navvlm.checkpoint import load_policy, save_policy

__all__ = [
    "apply_published",
    "is_hf",
    "load_any",
    "new_policy",
    "prepare_for_rl",
    "published_layout",
    "publishable",
    "rl_reference",
    "save_any",
    "trainable_parameters",
]


def is_hf(policy) -> bool:
    """Whether ``policy`` is a Hugging Face policy (:class:`HFPolicy`), by its attributes."""
    return hasattr(policy, "vocab_record") and hasattr(policy, "tokenizer")


def load_any(path: str | Path, cfg=None):
    """Load a policy checkpoint of either kind (integrity-checked, never unpickled).

    Args:
        path: ``NAME.safetensors`` (or ``NAME.json``) of a ``navvlm`` checkpoint, or a navrl
            Hugging Face checkpoint folder.
        cfg: A ``NavrlConfig``: an HF checkpoint loads on ``policy.hf.device`` in
            ``policy.hf.dtype`` (default: CPU, float32).

    Raises:
        CheckpointError: Not a checkpoint of either kind, or one that fails its checks.
    """
    if checkpoint_kind(path) == "navvlm":
        return load_policy(path)
    from rl_service.policy.hf.checkpoint import load_hf_policy

    device, dtype = (
        ("cpu", "float32") if cfg is None else (cfg.policy.hf.device, cfg.policy.hf.dtype)
    )
    return load_hf_policy(path, device, dtype)


def save_any(
    policy, path: str | Path, rvq_hash: str = "", extra: dict[str, Any] | None = None
) -> Path:
    """Write ``policy`` as a checkpoint of its kind at ``path``; returns what to load.

    ``navvlm``: ``NAME.safetensors`` + ``NAME.json``; ``hf``: the folder ``NAME`` (a
    ``.safetensors`` suffix on ``path`` is dropped), see :func:`checkpoint_target`.
    """
    if not is_hf(policy):
        return save_policy(policy, path, rvq_hash, extra)
    from rl_service.policy.hf.checkpoint import save_hf_policy

    return save_hf_policy(policy, checkpoint_target(path, "hf"), rvq_hash, extra)


def trainable_parameters(policy) -> list[torch.nn.Parameter]:
    """The parameters an optimiser updates (with LoRA: the adapters and token deltas)."""
    return [p for p in policy.model.parameters() if p.requires_grad]


def publishable(policy) -> dict[str, torch.Tensor]:
    """The tensors the learner publishes to inference servers (detached, contiguous, CPU)."""
    if is_hf(policy):
        from rl_service.policy.hf.checkpoint import publishable_state

        return publishable_state(policy)
    return {k: v.detach().contiguous().cpu() for k, v in policy.model.state_dict().items()}


def published_layout(policy) -> dict[str, torch.Tensor]:
    """The served policy's tensors an update must match, by name (shape and dtype)."""
    if is_hf(policy) and policy.lora:
        return {n: p for n, p in policy.model.named_parameters() if p.requires_grad}
    return dict(policy.model.state_dict())


def apply_published(policy, state: dict[str, torch.Tensor]) -> None:
    """Put a published update in place (exact names; shapes and dtypes checked first)."""
    if is_hf(policy):
        from rl_service.policy.hf.checkpoint import load_published_state

        load_published_state(policy, state)
    else:
        policy.model.load_state_dict(state, strict=True)


def prepare_for_rl(policy, cfg):
    """The policy GRPO trains and the fleet serves, from a loaded checkpoint (in place).

    ``navvlm`` and HF without LoRA (no adapters in the checkpoint, ``policy.hf.lora_rank``
    0): unchanged. HF with LoRA: a policy whose base is already the reference (a GRPO
    checkpoint, ``lora.reference_base``) is unchanged; otherwise any adapters are merged into
    the base and fresh zero adapters are added (the checkpoint's LoRA settings, or the
    config's), so that the base with adapters disabled is exactly the starting policy.
    """
    if not is_hf(policy):
        return policy
    lora = dict(policy.lora or {})
    hc = cfg.policy.hf
    if (not lora and hc.lora_rank == 0) or lora.get("reference_base"):
        return policy
    from rl_service.policy.hf.checkpoint import add_lora

    if lora:
        policy.model = policy.model.merge_and_unload()
        policy.lora = None
        rank, alpha, targets, dropout = (
            lora["rank"], lora["alpha"], tuple(lora["targets"]), lora["dropout"]
        )  # fmt: skip
    else:
        rank, alpha, targets, dropout = (
            hc.lora_rank,
            hc.lora_alpha,
            hc.lora_targets,
            hc.lora_dropout,
        )
    add_lora(policy, rank, alpha, targets, dropout)
    policy.lora["reference_base"] = True
    return policy


def rl_reference(policy, sft_checkpoint: str | Path, cfg):
    """The GRPO KL reference of ``policy`` (from :func:`prepare_for_rl`).

    HF with LoRA: None, meaning ``policy.reference()`` (the base with adapters disabled, no
    second copy of the weights). Otherwise a frozen copy of ``sft_checkpoint``.
    """
    if is_hf(policy) and policy.lora:
        return None
    return load_any(sft_checkpoint, cfg)


def new_policy(cfg, vocab=None):
    """A policy to start SFT from: the built-in model of ``policy.preset``, or the HF base.

    ``policy.backend: hf`` builds it from ``policy.hf.path`` (a base Qwen-VL folder, its
    vocabulary extended, with LoRA adapters when ``policy.hf.lora_rank > 0``; or a navrl HF
    checkpoint).
    """
    from rl_service.tokens.vocab import Vocabulary

    vocab = vocab or Vocabulary.from_config(cfg.tokens)
    if cfg.policy.backend == "hf":
        from rl_service.policy.hf.checkpoint import hf_policy_from_config

        return hf_policy_from_config(cfg, vocab)
    from rl_service.policy.backend import TorchPolicy
    from rl_service.policy.navvlm.model import NavVLM

    model = NavVLM.from_preset(cfg.policy.preset, vocab.size)
    return TorchPolicy(model, vocab, cfg.history, cfg.policy.max_instruction_bytes)
