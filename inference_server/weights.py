"""What an inference server checks of verified weights before and after it swaps them in.

:func:`loadable` reads a verified payload and checks it against the served model (names,
shapes, dtypes, finiteness) before any tensor is copied. :class:`VersionFloor` is the
oldest version a server still takes: genuine, signed weights of an earlier version (a
replay of old chunks to a freshly started server) are refused, whether older than the
checkpoint it started from, or older than the newest version of the same run and epoch it
has served, this start or an earlier one (the floor is kept in a small JSON file when the
server has one, ``--floor-file``; a file there that holds no floor stops the server).
:func:`vision_digest` hashes the vision encoder's tensors, so a swap that leaves them
unchanged keeps the frame cache's encoded frames.

Offers:
    loadable, VersionFloor, FLOOR_FILE_MAX_BYTES, vision_digest.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from rl_service.policy import published_layout
from rl_service.runtime.atomic import atomic_write

__all__ = ["FLOOR_FILE_MAX_BYTES", "VersionFloor", "loadable", "vision_digest"]


def loadable(policy, payload: bytes) -> dict[str, torch.Tensor]:
    """The tensors of ``payload``, checked against the served model before any is copied.

    Raises:
        ValueError: other names, shapes or dtypes than the model's, or non-finite values.
        Exception: whatever safetensors raises on bytes that are not safetensors.
    """
    from safetensors.torch import load as load_tensors

    state = load_tensors(payload)
    want = published_layout(policy)
    if set(state) != set(want):
        extra, lacking = sorted(set(state) - set(want)), sorted(set(want) - set(state))
        raise ValueError(
            f"expected the served model's {len(want)} tensors, got {len(state)} "
            f"(unexpected {extra[:3]}, missing {lacking[:3]})"
        )
    for name, t in state.items():
        w = want[name]
        if t.shape != w.shape or t.dtype != w.dtype:
            raise ValueError(
                f"{name}: expected {w.dtype} {list(w.shape)}, got {t.dtype} {list(t.shape)}"
            )
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise ValueError(f"{name}: expected finite values, got NaN or inf")
    return state


def _vision_tensors(policy) -> dict[str, torch.Tensor] | None:
    """The tensors ``encode_frames`` reads, by name; None if not known.

    The built-in model's ``vision`` module, or a Hugging Face model's ``visual`` tower (its
    LoRA adapters included).
    """
    model = getattr(policy, "model", None)
    if model is None:
        return None
    vision = getattr(model, "vision", None)
    if isinstance(vision, torch.nn.Module):
        return dict(vision.state_dict())
    state = model.state_dict()
    found = {k: v for k, v in state.items() if k.startswith("visual.") or ".visual." in k}
    return found or None


def vision_digest(policy) -> str | None:
    """A BLAKE2b digest of the vision encoder's tensors (names, dtypes, shapes, bytes).

    Two digests are equal exactly when the frames a policy encodes are encoded by the same
    weights. None when the policy's vision encoder is not known (every swap then counts as
    a change of it).
    """
    tensors = _vision_tensors(policy)
    if tensors is None:
        return None
    h = hashlib.blake2b(digest_size=16)
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(f"{name}|{t.dtype}|{list(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


FLOOR_FILE_MAX_BYTES = 64 * 1024
"""The most a floor file may hold (one JSON object of three fields is under 200 bytes)."""

_FLOOR_KEYS = ("run_id", "epoch", "version")


class VersionFloor:
    """The oldest weights a server takes: its checkpoint's version and the newest it served.

    ``(run_id, epoch, version)`` of the newest weights served is kept in ``path`` (a JSON
    object of exactly those three keys, replaced atomically after each swap by
    :func:`rl_service.runtime.atomic.atomic_write`; None: in memory only), so a restarted
    server has the floor it had. A newer epoch of the same run, or another run, is not
    bounded by the served version (a restarted learner republishes from its checkpoint; a
    new run starts over), but nothing older than the checkpoint's version is taken.

    At start-up a missing file means no floor but the checkpoint's (a first start). A file
    that is there but does not hold a floor (not a regular file, over
    :data:`FLOOR_FILE_MAX_BYTES`, not UTF-8 JSON, other keys, a run id that is not a
    string, an epoch or version that is not an integer >= 0: a bool, a float, NaN) stops
    the server: starting with no floor would take a replay of old weights the floor was
    kept to refuse. Fix or remove the file to start.

    Args:
        checkpoint_version: ``policy_version`` of the checkpoint the server started from.
        path: The floor file, or None.

    Raises:
        ValueError: ``path`` exists but does not hold a floor (names the file and what is wrong).
    """

    def __init__(self, checkpoint_version: int, path: str | Path | None = None) -> None:
        self.checkpoint_version = int(checkpoint_version)
        self.path = Path(path) if path else None
        self.served: tuple[str, int, int] | None = None  # (run_id, epoch, version)
        if self.path is not None and (self.path.exists() or self.path.is_symlink()):
            self.served = self.read(self.path)

    @staticmethod
    def read(path: Path) -> tuple[str, int, int]:
        """``(run_id, epoch, version)`` of a floor file (see the class docstring).

        Raises:
            ValueError: The file does not hold a floor; the message names the file, what
                was expected and what it holds.
        """
        try:
            return VersionFloor._parse(path)
        except ValueError as exc:
            raise ValueError(
                f"{exc}; a server does not start on a bad floor file (remove it to start "
                f"with the checkpoint's version as the only floor)"
            ) from exc

    @staticmethod
    def _parse(path: Path) -> tuple[str, int, int]:
        what = f"{path}: expected a version floor (a JSON object of {', '.join(_FLOOR_KEYS)})"
        if not path.is_file():
            raise ValueError(f"{what}, got something that is not a regular file")
        with path.open("rb") as f:
            raw = f.read(FLOOR_FILE_MAX_BYTES + 1)
        if len(raw) > FLOOR_FILE_MAX_BYTES:
            raise ValueError(f"{what}, got a file over {FLOOR_FILE_MAX_BYTES} bytes")

        def constant(name: str):
            raise ValueError(f"{name} is not a version")

        try:
            obj = json.loads(raw.decode("utf-8"), parse_constant=constant)
        except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeDecodeError too
            raise ValueError(f"{what}, got {type(exc).__name__}: {exc}"[:500]) from None
        if not isinstance(obj, dict):
            raise ValueError(f"{what}, got a JSON {type(obj).__name__}")
        if sorted(obj) != sorted(_FLOOR_KEYS):
            raise ValueError(f"{what}, got the keys {sorted(obj)}"[:500])
        run, epoch, version = (obj[k] for k in _FLOOR_KEYS)
        if not isinstance(run, str):
            raise ValueError(f"{path}: run_id: expected a string, got {run!r}"[:500])
        for name, v in (("epoch", epoch), ("version", version)):
            if type(v) is not int or v < 0:
                raise ValueError(f"{path}: {name}: expected an integer >= 0, got {v!r}"[:500])
        return run, epoch, version

    def refusal(self, run_id: str, epoch: int, version: int) -> str:
        """Why weights ``(run_id, epoch, version)`` are below the floor, or "" if they are not."""
        if version < self.checkpoint_version:
            return (
                f"expected version >= {self.checkpoint_version} (the checkpoint this server "
                f"started from), got an older version {version}"
            )
        if self.served is None:
            return ""
        run, ep, v = self.served
        if run_id == run and epoch < ep:
            return f"expected epoch >= {ep} of run {run!r} (served before), got {epoch}"
        if (run_id, epoch) == (run, ep) and version < v:
            return (
                f"expected version >= {v} of run {run!r} epoch {ep} (served before), got an "
                f"older version {version}"
            )
        return ""

    def raise_to(self, run_id: str, epoch: int, version: int) -> None:
        """Record weights just served (written to the file, atomically, when there is one)."""
        self.served = (run_id, int(epoch), int(version))
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        floor = {"run_id": run_id, "epoch": int(epoch), "version": int(version)}
        atomic_write(self.path, json.dumps(floor).encode())
