"""The learner's run folder, written so that a kill at any instruction leaves it resumable.

A checkpoint is one unit: ``ckpt/it<iteration>/`` holds the policy (safetensors + sidecar)
and the optimiser state, written into a temporary folder, each file fsynced, the folder
renamed into place and its parent fsynced. Only then is ``learner_state.json`` replaced
(temporary file, fsync, rename): it names the checkpoint folder it belongs to, so a state
never points at a half-written checkpoint and a checkpoint without a state is ignored.
``policy_latest.safetensors`` (+ ``.json``) is an export of the newest checkpoint for users
(each file replaced atomically), never read on resume. A Hugging Face policy is the folder
``policy/`` of the checkpoint (``policy_latest/`` the export; ``rl_service.policy.save_any``).
Older checkpoint folders are removed after the state moved on (the newest two are kept).

``metrics.jsonl`` is appended after each iteration; rows past the state's iteration (an
iteration that ran after the last checkpoint, before a kill) are cut on resume
(:func:`trim_metrics`), so the resumed run writes each iteration once. :func:`read_iteration`
tells how far a run got (for a supervisor that waits on it).

Generators (the trainer's, the sampler's) are saved whole by :func:`rng_state` and restored
by :func:`restore_rng`: the bit generator's state including its buffered 32-bit half
(``has_uint32``, ``uinteger``), so the next 32-bit draw of a resumed run is the uninterrupted
run's; a restore is checked to reproduce the saved state exactly. The process's global torch
generator (CPU) is saved as base64 bytes by :func:`torch_rng_state`. The atomic writes are
:mod:`rl_service.runtime.atomic`'s.

Offers:
    save_checkpoint, load_state, trim_metrics, read_iteration, rng_state,
    restore_rng, torch_rng_state, restore_torch_rng, STATE_FILE.
"""

from __future__ import annotations

import base64
import json
import shutil
from pathlib import Path
from typing import Any

import torch

from learner.grpo.rngstate import restore_rng, rng_state
from rl_service.runtime.atomic import atomic_write, fsync_path, fsync_tree

__all__ = [
    "STATE_FILE",
    "load_state",
    "read_iteration",
    "restore_rng",
    "rng_state",
    "restore_torch_rng",
    "save_checkpoint",
    "torch_rng_state",
    "trim_metrics",
]

STATE_FILE = "learner_state.json"
KEEP = 2  # checkpoint folders kept


def _optimizer_tensors(policy, opt) -> dict[str, torch.Tensor]:
    out = {}
    for i, p in enumerate(policy.model.parameters()):
        st = opt.state.get(p, {})
        for k in ("exp_avg", "exp_avg_sq"):
            if k in st:
                out[f"{i}.{k}"] = st[k].contiguous()
        if "step" in st:
            out[f"{i}.step"] = torch.as_tensor(st["step"], dtype=torch.float32).reshape(1)
    return out


def save_checkpoint(run: Path, trainer, state: dict[str, Any]) -> Path:
    """Write the policy, optimiser and ``state`` (JSON-able) as one unit; returns its folder.

    Raises:
        ValueError: A non-finite weight (nothing is written: a run never checkpoints NaN).
    """
    from safetensors.torch import save_file

    from rl_service.policy import save_any

    policy = trainer.policy
    bad = [n for n, p in policy.model.named_parameters() if not torch.isfinite(p).all()]
    if bad:
        raise ValueError(f"refusing to checkpoint non-finite weights: {bad[:3]}")
    root = run / "ckpt"
    root.mkdir(parents=True, exist_ok=True)
    name = f"it{int(state['iteration']):06d}"
    final, tmp = root / name, root / f".{name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    saved = save_any(policy, tmp / "policy.safetensors")  # a Hugging Face policy: tmp/policy/
    folder = saved.is_dir()
    save_file(_optimizer_tensors(policy, trainer.opt), str(tmp / "optimizer.safetensors"))
    fsync_tree(tmp)
    if final.exists():  # the same iteration saved before a kill, its state not yet moved
        shutil.rmtree(final)
    tmp.rename(final)
    fsync_path(root)
    atomic_write(run / STATE_FILE, json.dumps({**state, "checkpoint": f"ckpt/{name}"}).encode())
    if folder:  # a Hugging Face folder: copied beside, swapped in
        _export_folder(final / saved.name, run / "policy_latest")
    else:
        atomic_write(run / "policy_latest.safetensors", (final / "policy.safetensors").read_bytes())
        atomic_write(run / "policy_latest.json", (final / "policy.json").read_bytes())
    for old in sorted(p for p in root.iterdir() if p.name.startswith("it"))[:-KEEP]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def _export_folder(src: Path, dst: Path) -> None:
    """Copy a checkpoint folder to ``dst``: into ``.dst.tmp`` first, then renamed into place.

    A folder cannot replace another atomically: between removing the old export and the
    rename there is none (the export is for users; resume reads ``ckpt/`` only).
    """
    tmp = dst.with_name(f".{dst.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    shutil.rmtree(dst, ignore_errors=True)
    tmp.rename(dst)
    fsync_path(dst.parent)


def load_state(run: Path, trainer=None) -> dict[str, Any] | None:
    """The run's state (None on a fresh run); loads its optimiser state into ``trainer``.

    The policy to resume from is ``state["policy_path"]``: the checkpoint folder's (the
    state's own), or ``policy_latest.safetensors`` for a state written before checkpoint
    folders existed.
    """
    from safetensors.torch import load_file

    path = run / STATE_FILE
    if not path.is_file():
        return None
    state = json.loads(path.read_text())
    folder = run / state["checkpoint"] if "checkpoint" in state else run
    state["policy_path"] = str(
        folder / ("policy.safetensors" if "checkpoint" in state else "policy_latest.safetensors")
    )
    if (folder / "policy").is_dir():  # a Hugging Face policy's checkpoint folder
        state["policy_path"] = str(folder / "policy")
    opt_path = folder / "optimizer.safetensors"
    if trainer is not None and opt_path.is_file():
        saved = load_file(str(opt_path))
        for i, p in enumerate(trainer.policy.model.parameters()):
            if f"{i}.exp_avg" in saved:
                trainer.opt.state[p] = {
                    "exp_avg": saved[f"{i}.exp_avg"],
                    "exp_avg_sq": saved[f"{i}.exp_avg_sq"],
                    "step": saved[f"{i}.step"][0].clone(),
                }
    return state


def torch_rng_state() -> str:
    """The global torch (CPU) generator's whole state, base64 (JSON-able)."""
    return base64.b64encode(torch.get_rng_state().numpy().tobytes()).decode("ascii")


def restore_torch_rng(saved: str) -> None:
    """Set the global torch (CPU) generator to a :func:`torch_rng_state`, checked to read back.

    Raises:
        ValueError: ``saved`` is not base64 of a torch generator state.
    """
    try:
        raw = base64.b64decode(saved.encode("ascii"), validate=True)
        torch.set_rng_state(torch.frombuffer(bytearray(raw), dtype=torch.uint8))
    except (ValueError, RuntimeError, AttributeError) as exc:
        raise ValueError(f"torch rng state: expected base64 of a generator state ({exc})") from exc
    if torch_rng_state() != saved:
        raise ValueError("torch rng state: did not read back as saved")


def trim_metrics(run: Path, iteration: int) -> int:
    """Cut ``metrics.jsonl`` to the rows of iterations ``<= iteration``; returns rows cut.

    A torn last line (a kill mid-append) is cut too.
    """
    path = run / "metrics.jsonl"
    if not path.is_file():
        return 0
    keep, cut = [], 0
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            cut += 1
            continue
        if int(row.get("iteration", 0)) <= iteration:
            keep.append(line)
        else:
            cut += 1
    if cut:
        atomic_write(path, "".join(f"{x}\n" for x in keep).encode())
    return cut


def read_iteration(run_dir: str | Path, from_metrics: bool = False) -> int:
    """Iterations a run has finished: its checkpoint state's (0 without one).

    With ``from_metrics`` the last row of ``metrics.jsonl`` instead (ahead of the checkpoint
    between saves; for progress lines; 0 while it is missing, empty or a line half-written).
    """
    run = Path(run_dir)
    if from_metrics:
        path = run / "metrics.jsonl"
        if not path.is_file():  # not written yet
            return 0
        try:
            rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        except ValueError:  # a line half-written
            return 0
        return int(rows[-1]["iteration"]) if rows else 0
    state = run / STATE_FILE
    return int(json.loads(state.read_text())["iteration"]) if state.is_file() else 0
