"""Policy checkpoints: safetensors weights plus a JSON sidecar; loading never unpickles.

``<name>.safetensors`` holds the parameters; ``<name>.json`` the model spec, the vocabulary
layout, the history settings, the RVQ codebook hash, the policy version and the sha256 of the
weights file (checked on load).

The sidecar's layout and the codebook checks are torch-free, in :mod:`rl_service.policy.meta`.

Offers:
    save_policy, load_policy, FORMAT.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from rl_service.config import HistoryConfig
from rl_service.policy.meta import NAVVLM_FORMAT as FORMAT
from rl_service.policy.meta import CheckpointError, navvlm_paths, read_sidecar
from rl_service.policy.navvlm.model import ModelSpec, NavVLM
from rl_service.tokens.vocab import Vocabulary

__all__ = ["FORMAT", "load_policy", "save_policy"]


def save_policy(
    policy, path: str | Path, rvq_hash: str = "", extra: dict[str, Any] | None = None
) -> Path:
    """Write a TorchPolicy to ``path`` (.safetensors + .json); returns the weights path."""
    from safetensors.torch import save_file

    weights, sidecar = navvlm_paths(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in policy.model.state_dict().items()}
    save_file(state, str(weights), metadata={"format": FORMAT})
    h = policy.history
    meta = {
        "format": FORMAT,
        "spec": policy.model.spec.to_dict(),
        "vocab": policy.vocab.to_dict(),
        "history": {
            k: getattr(h, k)
            for k in ("f_max", "tau_s", "tau_p", "max_frames", "visual_token_budget")
        },
        "max_instruction_bytes": policy.max_instruction_bytes,
        "policy_version": policy.policy_version,
        "rvq_codebook_hash": rvq_hash,
        "weights_sha256": hashlib.sha256(weights.read_bytes()).hexdigest(),
        **(extra or {}),
    }
    sidecar.write_text(json.dumps(meta, indent=2))
    return weights


def load_policy(path: str | Path):
    """Load a policy written by :func:`save_policy` (integrity-checked, no pickle)."""
    from safetensors.torch import load_file

    from rl_service.policy.backend import TorchPolicy

    weights, sidecar = navvlm_paths(path)
    for p in (weights, sidecar):
        if not p.is_file():
            raise CheckpointError(f"checkpoint file not found: {p}")
    meta = read_sidecar(sidecar, FORMAT)
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    if digest != meta.get("weights_sha256"):
        raise CheckpointError(f"{weights}: sha256 {digest[:12]}... does not match the sidecar")
    try:
        vocab = Vocabulary.from_dict(meta["vocab"])
        spec = ModelSpec(**meta["spec"])
        history = HistoryConfig(**meta["history"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{sidecar}: bad sidecar ({exc})") from exc
    model = NavVLM(spec)
    state = load_file(str(weights))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{weights}: missing {missing[:3]} / unexpected {unexpected[:3]} tensors"
        )
    policy = TorchPolicy(
        model, vocab, history, meta["max_instruction_bytes"], meta["policy_version"]
    )
    policy.meta = meta
    return policy
