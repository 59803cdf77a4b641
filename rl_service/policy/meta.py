"""Policy checkpoint metadata, read without torch: where the sidecar is and what it records.

A checkpoint's kind is read from what is on disk, never from a flag:

- ``NAME.safetensors`` + ``NAME.json`` (format ``navrl-policy-v1``): the built-in ``navvlm``
  policy (:mod:`rl_service.policy.navvlm.checkpoint`);
- a folder holding ``navrl.json`` (format ``navrl-hf-policy-v1``): a Hugging Face policy
  (:mod:`rl_service.policy.hf.checkpoint`).

Every reader of a sidecar (the two loaders, :mod:`rl_service.policy.store`, ``navrl up``'s
preflight, the simulator worker's codebook check) goes through this module, so that the
layout and the error words live in one place. Nothing here imports torch or transformers.

Offers:
    CheckpointError, NAVVLM_FORMAT, HF_FORMAT, HF_SIDECAR, navvlm_paths, sidecar_path,
    read_sidecar, checkpoint_kind, checkpoint_target, checkpoint_exists, checkpoint_meta,
    checkpoint_codebook, checkpoint_digest, codebook_hash, check_codebook.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

__all__ = [
    "HF_FORMAT",
    "HF_SIDECAR",
    "NAVVLM_FORMAT",
    "CheckpointError",
    "check_codebook",
    "checkpoint_codebook",
    "checkpoint_digest",
    "checkpoint_exists",
    "checkpoint_kind",
    "checkpoint_meta",
    "checkpoint_target",
    "codebook_hash",
    "navvlm_paths",
    "read_sidecar",
    "sidecar_path",
]

NAVVLM_FORMAT = "navrl-policy-v1"  # the built-in policy's sidecar (and weights metadata)
HF_FORMAT = "navrl-hf-policy-v1"  # a Hugging Face policy folder's sidecar
HF_SIDECAR = "navrl.json"  # the sidecar's name inside a Hugging Face policy folder


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt or inconsistent."""


def _stem(path: Path) -> Path:
    return path.with_suffix("") if path.suffix in (".safetensors", ".json") else path


def navvlm_paths(path: str | Path) -> tuple[Path, Path]:
    """``(NAME.safetensors, NAME.json)`` of a built-in checkpoint named by ``NAME[.suffix]``."""
    stem = _stem(Path(path))
    return stem.with_suffix(".safetensors"), stem.with_suffix(".json")


def sidecar_path(path: str | Path) -> Path:
    """The sidecar of the checkpoint named by ``path``, by its shape alone (no checks).

    A folder: its ``navrl.json``; anything else: ``NAME.json`` beside ``NAME.safetensors``.
    """
    path = Path(path)
    return path / HF_SIDECAR if path.is_dir() else navvlm_paths(path)[1]


def read_sidecar(sidecar: Path, fmt: str) -> dict[str, Any]:
    """The JSON object of a sidecar that must name format ``fmt``.

    Raises:
        CheckpointError: The file is not JSON, or names another format.
    """
    try:
        meta = json.loads(sidecar.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{sidecar}: not JSON ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise CheckpointError(f"{sidecar}: expected format {fmt!r}, got {got!r}")
    return meta


def checkpoint_kind(path: str | Path) -> str:
    """``"navvlm"`` or ``"hf"``: the kind of the checkpoint at ``path``, from what is on disk.

    Raises:
        CheckpointError: Nothing there, or something that is neither kind (e.g. a base
            Hugging Face model folder without navrl's sidecar).
    """
    path = Path(path)
    if path.is_dir():
        if (path / HF_SIDECAR).is_file():
            return "hf"
        hint = (
            " (a Hugging Face model folder: point policy.hf.path at it and run navrl sft first)"
            if (path / "config.json").is_file()
            else ""
        )
        raise CheckpointError(
            f"{path}: expected a policy checkpoint (NAME.safetensors with NAME.json, or a "
            f"navrl Hugging Face folder holding {HF_SIDECAR}), got a folder without "
            f"{HF_SIDECAR}{hint}"
        )
    if navvlm_paths(path)[0].is_file():
        return "navvlm"
    raise CheckpointError(
        f"checkpoint not found: {path} (expected NAME.safetensors with NAME.json, or a folder "
        f"holding {HF_SIDECAR})"
    )


def checkpoint_target(path: str | Path, backend: str) -> Path:
    """Where a ``backend`` policy asked to go to ``path`` is written.

    ``navvlm``: ``NAME.safetensors`` (beside ``NAME.json``); ``hf``: the folder ``NAME``.
    """
    stem = _stem(Path(path))
    return stem if backend == "hf" else stem.with_suffix(".safetensors")


def checkpoint_exists(path: str | Path) -> bool:
    """Whether a checkpoint of either kind is at ``path`` (weights and sidecar present)."""
    path = Path(path)
    if path.is_dir():
        return (path / HF_SIDECAR).is_file()
    return all(p.is_file() for p in navvlm_paths(path))


def checkpoint_meta(path: str | Path) -> dict[str, Any]:
    """The sidecar of a checkpoint of either kind, read without loading any weights.

    Raises:
        CheckpointError: No checkpoint there, or a sidecar that is not JSON.
    """
    checkpoint_kind(path)
    side = sidecar_path(path)
    try:
        return json.loads(side.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{side}: unreadable sidecar ({exc})") from exc


def checkpoint_codebook(path: str | Path) -> str:
    """The RVQ codebook hash the checkpoint was trained with ("" when none is recorded)."""
    return str(checkpoint_meta(path).get("rvq_codebook_hash") or "")


def checkpoint_digest(path: str | Path) -> str:
    """One sha256 naming the checkpoint's weights, from its sidecar ("" when unreadable).

    ``navvlm``: the weights file's sha256 the sidecar records; ``hf``: the sha256 of the
    sidecar's sorted ``{file: sha256}`` table (both loaders check the files against it).
    """
    try:
        meta = checkpoint_meta(path)
    except CheckpointError:
        return ""
    if meta.get("format") == HF_FORMAT:
        table = json.dumps(meta.get("sha256") or {}, sort_keys=True).encode()
        return hashlib.sha256(table).hexdigest()
    return str(meta.get("weights_sha256", ""))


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
