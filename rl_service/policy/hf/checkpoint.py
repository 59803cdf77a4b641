"""Hugging Face policy checkpoints, LoRA adapters, and building an HF policy from config.

A checkpoint is a folder in the Hugging Face format plus navrl's sidecar::

    <dir>/config.json, model*.safetensors     the model (the base, without adapters)
    <dir>/tokenizer*.json ...                 the tokenizer, with navrl's added tokens
    <dir>/adapter/adapter_config.json,        the LoRA adapter (peft), only when LoRA is on
          adapter_model.safetensors
    <dir>/navrl.json                          vocabulary layout and the added tokens' ids,
                                              history settings, RVQ codebook hash, policy
                                              version, LoRA settings, sha256 of every
                                              safetensors file (checked on load)

Loading never unpickles: every weights file must be safetensors and is hashed against the
sidecar before ``from_pretrained(..., use_safetensors=True, trust_remote_code=False)``.

LoRA (:func:`add_lora`): peft adapters on the language model's target modules, plus peft's
trainable-token deltas on the added tokens' embedding and LM-head rows (the new tokens must
learn, and only their rows do); everything else is frozen. The GRPO reference policy is the
base with adapters disabled (:meth:`HFPolicy.reference`), no second copy of the weights.

Weight publication (:func:`publishable_state` / :func:`load_published_state`): the full
state without LoRA, only the adapter tensors (LoRA and token deltas) with it.

Offers:
    save_hf_policy, load_hf_policy, add_lora, hf_policy_from_config, load_pretrained,
    publishable_state, load_published_state, write_tiny_base, HF_FORMAT.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from rl_service.policy.hf.backend import HFPolicy, resolve_device, resolve_dtype
from rl_service.policy.meta import HF_FORMAT, CheckpointError, read_sidecar
from rl_service.policy.meta import HF_SIDECAR as SIDECAR
from rl_service.tokens.vocab import Vocabulary

__all__ = [
    "HF_FORMAT",
    "add_lora",
    "hf_policy_from_config",
    "load_hf_policy",
    "load_pretrained",
    "load_published_state",
    "publishable_state",
    "save_hf_policy",
    "write_tiny_base",
]

ADAPTER = "adapter"
_HISTORY_KEYS = ("f_max", "tau_s", "tau_p", "max_frames", "visual_token_budget")


def _model_class(model_type: str):
    import transformers

    classes = {
        "qwen3_vl": "Qwen3VLForConditionalGeneration",
        "qwen2_5_vl": "Qwen2_5_VLForConditionalGeneration",
    }
    if model_type not in classes:
        raise CheckpointError(f"model_type: expected one of {list(classes)}, got {model_type!r}")
    return getattr(transformers, classes[model_type])


def load_pretrained(path: str | Path, device: str = "cpu", dtype: str = "float32"):
    """A local Qwen-VL folder -> ``(model, tokenizer)``, safetensors only, no remote code.

    Raises:
        CheckpointError: The folder is missing, holds no safetensors weights, or is of
            another model type.
    """
    from transformers import AutoConfig, AutoTokenizer

    path = Path(path)
    if not (path / "config.json").is_file():
        raise CheckpointError(f"{path}: expected a Hugging Face model folder with config.json")
    if not list(path.glob("*.safetensors")):
        raise CheckpointError(f"{path}: expected *.safetensors weights (pickles are not read)")
    config = AutoConfig.from_pretrained(path, trust_remote_code=False)
    cls = _model_class(config.model_type)
    model = cls.from_pretrained(
        path,
        use_safetensors=True,
        trust_remote_code=False,
        dtype=resolve_dtype(dtype),
        device_map=None,
    )
    model = model.to(resolve_device(device)).eval()
    tokenizer = AutoTokenizer.from_pretrained(path, trust_remote_code=False)
    return model, tokenizer


def add_lora(
    policy: HFPolicy,
    rank: int = 16,
    alpha: float = 32.0,
    targets: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj"),
    dropout: float = 0.0,
) -> HFPolicy:
    """Wrap the policy's model with peft LoRA adapters (in place); returns the policy.

    The adapters start at zero (LoRA's B = 0), so the policy is unchanged until trained; the
    added tokens' embedding and LM-head rows train through peft's trainable-token deltas.
    Only adapter parameters require grad afterwards.
    """
    from peft import LoraConfig, get_peft_model

    if hasattr(policy.model, "disable_adapter"):
        raise ValueError("add_lora: the policy already has adapters")
    fams = policy.vocab_record["families"].values()
    first, last = min(f for f, _ in fams), max(f + c for f, c in fams)
    cfg = LoraConfig(
        r=rank,
        lora_alpha=alpha,
        target_modules=list(targets),
        lora_dropout=dropout,
        trainable_token_indices={"embed_tokens": list(range(first, last))},
    )
    policy.model = get_peft_model(policy._hf, cfg)  # noqa: SLF001 (the wrapped HF model)
    policy.lora = {"rank": rank, "alpha": alpha, "targets": list(targets), "dropout": dropout}
    return policy


def _base_state(policy: HFPolicy) -> dict[str, torch.Tensor]:
    """The base model's tensors without peft's adapter tensors, under the base's own names."""
    state = {}
    for key, value in policy._hf.state_dict().items():  # noqa: SLF001
        if ".lora_" in key or "trainable_tokens_delta" in key:
            continue
        key = key.replace(".token_adapter.", ".").replace(".base_layer.", ".")
        state[key] = value.detach().contiguous()
    return state


def publishable_state(policy: HFPolicy) -> dict[str, torch.Tensor]:
    """What the learner publishes to inference servers: tensors by name, detached, on CPU.

    With LoRA only the trainable adapter tensors (the base is the same on every server);
    without it the whole model.
    """
    if policy.lora:
        named = [(n, p) for n, p in policy.model.named_parameters() if p.requires_grad]
    else:
        named = list(policy.model.state_dict().items())
    return {n: p.detach().contiguous().cpu() for n, p in named}


def load_published_state(policy: HFPolicy, state: dict[str, torch.Tensor]) -> None:
    """Apply :func:`publishable_state` of a policy of the same layout (in place).

    Raises:
        CheckpointError: Names, shapes or dtypes differ from the policy's, or a tensor is
            not finite; nothing is applied then.
    """
    own = dict(policy.model.named_parameters()) if policy.lora else policy.model.state_dict()
    if policy.lora:
        own = {n: p for n, p in own.items() if p.requires_grad}
    if set(state) != set(own):
        missing, extra = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        raise CheckpointError(f"published state: missing {missing[:3]}, unexpected {extra[:3]}")
    for name, value in state.items():
        if value.shape != own[name].shape or value.dtype != own[name].dtype:
            raise CheckpointError(
                f"published state: {name} is {value.dtype} {tuple(value.shape)}, expected "
                f"{own[name].dtype} {tuple(own[name].shape)}"
            )
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise CheckpointError(f"published state: {name} is not finite")
    with torch.no_grad():
        for name, value in state.items():
            own[name].copy_(value)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def save_hf_policy(
    policy: HFPolicy, folder: str | Path, rvq_hash: str = "", extra: dict[str, Any] | None = None
) -> Path:
    """Write a checkpoint folder (see the module docstring); returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lora = getattr(policy, "lora", None)
    hf = policy._hf  # noqa: SLF001
    hf.save_pretrained(folder, state_dict=_base_state(policy), safe_serialization=True)
    policy.tokenizer.save_pretrained(folder)
    if lora:
        policy.model.save_pretrained(folder / ADAPTER, safe_serialization=True)
    files = sorted(folder.rglob("*.safetensors"))
    meta = {
        "format": HF_FORMAT,
        "model_type": policy.family,
        "vocab": policy.vocab.to_dict(),
        "added_tokens": policy.vocab_record,
        "history": {k: getattr(policy.history, k) for k in _HISTORY_KEYS},
        "image_size": policy.image_size,
        "max_instruction_tokens": policy.max_instruction_tokens,
        "policy_version": policy.policy_version,
        "rvq_codebook_hash": rvq_hash,
        "stop_shift": float(getattr(policy, "stop_shift", 0.0)),
        "lora": lora,
        "sha256": {str(p.relative_to(folder)): _sha256(p) for p in files},
        **(extra or {}),
    }
    (folder / SIDECAR).write_text(json.dumps(meta, indent=2))
    return folder


def load_hf_policy(folder: str | Path, device: str = "cpu", dtype: str = "float32") -> HFPolicy:
    """Load a folder written by :func:`save_hf_policy` (integrity-checked, no pickle)."""
    from rl_service.config import HistoryConfig

    folder = Path(folder)
    sidecar = folder / SIDECAR
    if not sidecar.is_file():
        raise CheckpointError(f"checkpoint sidecar not found: {sidecar}")
    meta = read_sidecar(sidecar, HF_FORMAT)
    hashes = meta.get("sha256") or {}
    present = {str(p.relative_to(folder)) for p in folder.rglob("*.safetensors")}
    if not hashes or present != set(hashes):
        raise CheckpointError(
            f"{folder}: safetensors files {sorted(present)} do not match the sidecar's "
            f"{sorted(hashes)}"
        )
    for name, digest in hashes.items():
        if _sha256(folder / name) != digest:
            raise CheckpointError(f"{folder / name}: sha256 does not match the sidecar")
    pickles = [p for p in folder.rglob("*") if p.suffix in (".bin", ".pt", ".pth", ".pkl")]
    if pickles:
        raise CheckpointError(f"{folder}: refusing pickled files {[p.name for p in pickles]}")
    try:
        vocab = Vocabulary.from_dict(meta["vocab"])
        history = HistoryConfig(**meta["history"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{sidecar}: bad sidecar ({exc})") from exc
    model, tokenizer = load_pretrained(folder, device, dtype)
    policy = HFPolicy(
        model,
        tokenizer,
        vocab,
        history,
        image_size=meta["image_size"],
        max_instruction_tokens=meta["max_instruction_tokens"],
        policy_version=meta["policy_version"],
    )
    if policy.vocab_record["families"] != meta["added_tokens"]["families"]:
        raise CheckpointError(f"{folder}: the tokenizer's added-token ids differ from the sidecar")
    policy.vocab_record = meta["added_tokens"]
    lora = meta.get("lora")
    if lora:
        from peft import PeftModel

        policy.model = PeftModel.from_pretrained(
            model, folder / ADAPTER, is_trainable=True, use_safetensors=True
        )
        policy.lora = lora
    policy.stop_shift = float(meta.get("stop_shift", 0.0))
    policy.meta = meta
    return policy


def hf_policy_from_config(cfg, vocab: Vocabulary | None = None) -> HFPolicy:
    """Build the policy ``cfg.policy.hf`` describes (a navrl checkpoint or a base model).

    A folder with ``navrl.json`` is a navrl checkpoint and loads as such; any other Qwen-VL
    folder is a base model whose vocabulary is extended here, with LoRA adapters added when
    ``cfg.policy.hf.lora_rank > 0``. With ``policy.hf.tiny`` a missing folder is first
    created with a tiny random Qwen3-VL (:func:`write_tiny_base`).
    """
    hc = cfg.policy.hf
    if not hc.path:
        raise CheckpointError("policy.hf.path: expected a local model folder, got ''")
    if hc.tiny and not Path(hc.path).exists():  # smoke runs: a tiny random base, built here
        write_tiny_base(hc.path, hc.image_size)
    if (Path(hc.path) / SIDECAR).is_file():
        return load_hf_policy(hc.path, hc.device, hc.dtype)
    model, tokenizer = load_pretrained(hc.path, hc.device, hc.dtype)
    policy = HFPolicy(
        model,
        tokenizer,
        vocab or Vocabulary.from_config(cfg.tokens),
        cfg.history,
        image_size=hc.image_size,
        max_instruction_tokens=hc.max_instruction_tokens,
    )
    if hc.lora_rank > 0:
        add_lora(policy, hc.lora_rank, hc.lora_alpha, hc.lora_targets, hc.lora_dropout)
    return policy


def write_tiny_base(folder, image_size: int = 32, seed: int = 0, **text):
    """Write a tiny random Qwen3-VL base model folder (config, safetensors, tokenizer).

    What ``policy.hf.tiny: true`` builds at ``policy.hf.path`` when that folder does not
    exist, so that a smoke run (``deploy/configs/quickstart_hf_tiny.yaml``) needs no model
    download. The folder loads like any local Qwen3-VL base (``load_pretrained``).

    Args:
        folder: The folder to create (refused if it exists and is not empty).
        image_size: Side of the frames the model will see (px), a multiple of 4.
        seed: Seed of the random initialisation.
        **text: Overrides of the text config (see :func:`tiny_qwen_vl`).

    Returns:
        The folder, as a ``Path``.
    """
    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()):
        raise FileExistsError(
            f"{folder}: expected a new folder for the tiny model, it is not empty"
        )
    from rl_service.policy.hf.tiny import tiny_qwen_vl, tiny_tokenizer

    tok = tiny_tokenizer()
    model = tiny_qwen_vl(tok, image_size=image_size, seed=seed, **text)
    tmp = folder.with_name(f".{folder.name}.tmp")
    model.save_pretrained(tmp, safe_serialization=True)
    tok.save_pretrained(tmp)
    tmp.rename(folder)
    return folder
