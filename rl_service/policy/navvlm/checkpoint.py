"""Policy checkpoints: safetensors weights plus a JSON sidecar; loading never unpickles.

``<name>.safetensors`` holds the parameters; ``<name>.json`` the model spec, the vocabulary
layout, the history settings, the RVQ codebook hash, the policy version and the sha256 of the
weights file (checked on load).

Offers:
    save_policy, load_policy, check_codebook, codebook_hash, CheckpointError.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from rl_service.config import HistoryConfig
from rl_service.policy.navvlm.model import ModelSpec, NavVLM
from rl_service.tokens.vocab import Vocabulary

__all__ = ["CheckpointError", "check_codebook", "codebook_hash", "load_policy", "save_policy"]

FORMAT = "navrl-policy-v1"


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt or inconsistent."""


def _paths(path: str | Path) -> tuple[Path, Path]:
    path = Path(path)
    stem = path.with_suffix("") if path.suffix in (".safetensors", ".json") else path
    return stem.with_suffix(".safetensors"), stem.with_suffix(".json")


def save_policy(
    policy, path: str | Path, rvq_hash: str = "", extra: dict[str, Any] | None = None
) -> Path:
    """Write a TorchPolicy to ``path`` (.safetensors + .json); returns the weights path."""
    from safetensors.torch import save_file

    weights, sidecar = _paths(path)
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

    weights, sidecar = _paths(path)
    for p in (weights, sidecar):
        if not p.is_file():
            raise CheckpointError(f"checkpoint file not found: {p}")
    try:
        meta = json.loads(sidecar.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{sidecar}: not JSON ({exc})") from exc
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{sidecar}: expected format {FORMAT!r}, got {meta.get('format')!r}")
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


def codebook_hash(policy) -> str:
    """The RVQ codebook hash a loaded checkpoint was trained with ("" when none is recorded)."""
    return (getattr(policy, "meta", None) or {}).get("rvq_codebook_hash") or ""


def check_codebook(policy, tokenizer, trained: str = "the checkpoint") -> None:
    """Refuse an RVQ tokenizer other than the one the checkpoint was trained with.

    A policy emits code indices; decoding them with other codebooks gives other waypoints,
    silently. ``policy`` is a loaded policy or its :func:`codebook_hash` (as a sim worker
    gets it in a job); an empty hash (a policy built in code, not loaded) passes. The error
    names the tokenizer's file (``RVQTokenizer.source``) and ``trained``, what the policy is.

    Raises:
        CheckpointError: The policy records a codebook hash and ``tokenizer`` has another.
    """
    want = policy if isinstance(policy, str) else codebook_hash(policy)
    if want and want != tokenizer.codebook_hash:
        where, got = tokenizer.source or "the tokenizer", tokenizer.codebook_hash[:12]
        raise CheckpointError(
            f"{where}: RVQ codebook hash {got} is not the one {trained} was trained with "
            f"({want[:12]}); pass the tokenizer of its data"
        )
