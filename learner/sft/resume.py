"""Resumable SFT: the training state of a run, saved as one unit so a kill loses minutes.

An SFT run writing ``out`` (``runs/x/sft.safetensors``) keeps its state in the folder
``<out>.resume/`` (``runs/x/sft.safetensors.resume/``), replaced every
``learner.sft.checkpoint_min`` minutes of training:

- ``model.safetensors``: every weight of the model (``safetensors.torch.save_model``: tied
  weights are stored once);
- ``optimizer.safetensors``: AdamW's moments and step count per trainable parameter, keyed by
  its index among the trainable parameters, and the torch generator's state;
- ``state.json``: the next step, the loss average, the training seconds spent (the time budget
  and the learning-rate schedule go on from them), the batch sampler's whole numpy generator
  state (:func:`learner.grpo.rngstate.rng_state`) and the run's fingerprint.

The folder is written as a temporary folder, every file fsynced, renamed into place, parent
fsynced (:func:`rl_service.runtime.atomic.replace_folder`), so a kill at any instruction
leaves either the previous state or the new one. A
rerun of the same command with the state present resumes from it; a state whose fingerprint
(data size, tokenizer, the ``learner.sft`` settings that shape the run, learning rate, time
budget) differs from the new run's is an error that names the differing keys, never a silent
restart. The folder is removed once the final checkpoint is written.

Offers:
    resume_dir, fingerprint, save_resume, load_resume.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from learner.grpo.rngstate import restore_rng, rng_state
from rl_service.runtime.atomic import aside, replace_folder

__all__ = ["fingerprint", "load_resume", "resume_dir", "save_resume"]

FORMAT = "navrl-sft-resume/1"
_SHAPING = ("batch_size", "pack_len", "history_grad", "max_steps", "pointing", "stop_cap")
_SHAPING += ("cluster_cap", "seed")


def resume_dir(out: str | Path) -> Path:
    """``<out>.resume``: where the SFT run writing ``out`` keeps its state."""
    out = Path(out)
    return out.with_name(out.name + ".resume")


def fingerprint(s, num_samples: int, codebook_hash: str, lr: float, budget_s: float) -> dict:
    """What must match for a saved state to be resumed by a new run (JSON-able)."""
    fp = {k: getattr(s, k) for k in _SHAPING}
    fp.update(num_samples=int(num_samples), codebook=codebook_hash, lr=float(lr))
    fp["budget_s"] = float(budget_s)
    return fp


def save_resume(
    folder: Path,
    model: torch.nn.Module,
    params: list[torch.nn.Parameter],
    opt: torch.optim.Optimizer,
    rng: np.random.Generator,
    state: dict[str, Any],
) -> None:
    """Replace ``folder`` with the run's state as one unit (see the module docstring).

    Raises:
        ValueError: A non-finite weight (nothing is written: a NaN run is never resumed).
    """
    from safetensors.torch import save_file, save_model

    bad = [i for i, p in enumerate(params) if not torch.isfinite(p).all()]
    if bad:
        raise ValueError(f"SFT resume state: refusing to save non-finite weights {bad[:3]}")
    tmp = folder.with_name(f".{folder.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_model(model, str(tmp / "model.safetensors"))
    tensors = {"torch_rng": torch.get_rng_state()}
    for i, p in enumerate(params):
        st = opt.state.get(p, {})
        for k in ("exp_avg", "exp_avg_sq"):
            if k in st:
                tensors[f"{i}.{k}"] = st[k].detach().contiguous()
        if "step" in st:
            tensors[f"{i}.step"] = torch.as_tensor(st["step"], dtype=torch.float64).reshape(1)
    save_file(tensors, str(tmp / "optimizer.safetensors"))
    meta = {"format": FORMAT, **state, "rng": rng_state(rng)}
    (tmp / "state.json").write_text(json.dumps(meta, indent=1))
    replace_folder(tmp, folder)


def load_resume(
    folder: Path,
    model: torch.nn.Module,
    params: list[torch.nn.Parameter],
    opt: torch.optim.Optimizer,
    rng: np.random.Generator,
    expected: dict,
) -> dict[str, Any] | None:
    """Load a saved state into the run's objects; returns ``state.json``, or None when absent.

    A kill between renaming the old state aside and the new one into place leaves only
    ``.<name>.old``: that whole previous state is resumed.

    Raises:
        ValueError: The state is another format, or its fingerprint differs from ``expected``
            (the message names each differing key, the saved and the new value, and the
            folder to remove to start over).
    """
    from safetensors.torch import load_file, load_model

    old = aside(folder)
    if not folder.exists() and old.exists():
        folder = old
    if not (folder / "state.json").exists():
        return None
    meta = json.loads((folder / "state.json").read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(
            f"{folder}: expected an SFT state of format {FORMAT}, got {meta.get('format')!r}"
        )
    saved = meta.get("fingerprint", {})
    diff = {k: (saved.get(k), v) for k, v in expected.items() if saved.get(k) != v}
    if diff:
        what = ", ".join(f"{k}: saved {a!r}, now {b!r}" for k, (a, b) in diff.items())
        raise ValueError(
            f"{folder}: this SFT state belongs to another run ({what}); rerun with the same "
            f"settings, or remove the folder to start over"
        )
    load_model(model, str(folder / "model.safetensors"))
    tensors = load_file(str(folder / "optimizer.safetensors"))
    torch.set_rng_state(tensors.pop("torch_rng"))
    for i, p in enumerate(params):
        if f"{i}.exp_avg" not in tensors:
            continue
        step = tensors[f"{i}.step"].reshape(()).to(torch.float32)
        opt.state[p] = {
            "step": step,
            "exp_avg": tensors[f"{i}.exp_avg"].to(p.dtype),
            "exp_avg_sq": tensors[f"{i}.exp_avg_sq"].to(p.dtype),
        }
    restore_rng(rng, meta["rng"], what=f"{folder} batch sampler")
    return meta
