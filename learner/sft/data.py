"""Expert data on disk: the shard format, the dataset, the balanced index and the tokenizer fit.

A data directory holds shards written by :func:`learner.sft.collect.collect`, one pair of files
per shard (``navrl-shard-v1``)::

    shard_<task>_<k>.safetensors   frames uint8 [N, H, W, 3]  observation at each decision
                                   z      float32 [N, T, 3]   the oracle's chunk (dx, dy, dtheta)
                                   apos   int32 [N]           affordance pointing index
                                   opos   int32 [N]           object pointing index
                                   stop   uint8 [N]           supervised stop label (0/1)
                                   keep   uint8 [N]           1: a training sample; 0: history only
                                   episode int32 [N]          index into the shard's episodes
                                   step   int32 [N]           decision index in its episode
    shard_<task>_<k>.json          {"format", "task", "image_size": [H, W], "episodes": [...],
                                    "qc": {...}}

Samples of an episode are contiguous and their ``step`` runs 0, 1, 2, ... (the last decision
may be missing: quality control drops a stop whose target is not visible). ``keep = 0`` marks
a state that stays for the history of later samples but is not itself supervised (an oracle
stop label before the final decision without the target in view, which only DAgger data
has; with it in view DAgger data keep it as a stop sample). Each episode entry holds
``scene_id``, ``scene_type``, ``seed``, ``instruction``, ``instruction_type``, ``success``,
``num_steps`` (decisions in the episode), ``num_samples`` (stored), ``target_seen``,
``last_dropped`` and ``actor`` (``"oracle"`` or ``"policy"``); ``qc`` counts what the
collector ran and removed while filling the shard.

Offers:
    FORMAT, TENSORS, EPISODE_KEYS: the format's name, tensor dtypes and episode keys.
    DatasetError: a missing or malformed shard; the message names the file and the key.
    write_shard / read_shard / shard_paths: one shard to and from disk.
    ExpertDataset: every shard of a directory, concatenated, with ``history(i)``.
    summarize: counts per task from the JSON files and the label tensors only.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "EPISODE_KEYS",
    "FORMAT",
    "TENSORS",
    "DatasetError",
    "ExpertDataset",
    "read_shard",
    "shard_paths",
    "summarize",
    "write_shard",
]

FORMAT = "navrl-shard-v1"
# name -> (dtype, ndim); every tensor has the same leading length N
TENSORS: dict[str, tuple[type[np.generic], int]] = {
    "frames": (np.uint8, 4),
    "z": (np.float32, 3),
    "apos": (np.int32, 1),
    "opos": (np.int32, 1),
    "stop": (np.uint8, 1),
    "keep": (np.uint8, 1),
    "episode": (np.int32, 1),
    "step": (np.int32, 1),
}
EPISODE_KEYS = (
    "scene_id",
    "scene_type",
    "seed",
    "instruction",
    "instruction_type",
    "success",
    "num_steps",
    "num_samples",
    "target_seen",
)
_SHARD_RE = re.compile(r"shard_(?P<task>[a-z]+)_(?P<k>\d+)\.json")


class DatasetError(ValueError):
    """A missing, unreadable or malformed shard (the message names the file and the key)."""


# --- one shard ------------------------------------------------------------------------------


def shard_paths(data_dir: str | Path, task: str | None = None) -> list[Path]:
    """The shard JSON files of a directory (of one task if given), sorted by task then index."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise FileNotFoundError(f"data directory not found: {data_dir}")
    found = []
    for p in data_dir.iterdir():
        m = _SHARD_RE.fullmatch(p.name)
        if m and task in (None, m["task"]):
            found.append((m["task"], int(m["k"]), p))
    return [p for _, _, p in sorted(found)]


def write_shard(stem: str | Path, meta: dict[str, Any], tensors: dict[str, np.ndarray]) -> None:
    """Write ``<stem>.safetensors`` then ``<stem>.json``, each atomically (temp file, rename).

    Args:
        stem: Path without suffix, e.g. ``data/shard_vln_0``.
        meta: The JSON part without ``format`` (added here): ``task``, ``image_size``,
            ``episodes`` and optionally ``qc``.
        tensors: Every tensor of :data:`TENSORS`, cast to its dtype here.
    """
    from safetensors.numpy import save_file

    stem = Path(stem)
    missing = sorted(set(TENSORS) - set(tensors))
    if missing:
        raise ValueError(f"{stem}: tensors {missing} missing; expected {sorted(TENSORS)}")
    arrays = {k: np.ascontiguousarray(tensors[k], dtype=dt) for k, (dt, _) in TENSORS.items()}
    st_path, json_path = stem.with_suffix(".safetensors"), stem.with_suffix(".json")
    tmp = st_path.with_name(st_path.name + ".tmp")
    save_file(arrays, str(tmp), metadata={"format": FORMAT})
    os.replace(tmp, st_path)
    tmp = json_path.with_name(json_path.name + ".tmp")
    tmp.write_text(json.dumps({"format": FORMAT, **meta}, indent=1) + "\n")
    os.replace(tmp, json_path)


def read_shard(json_path: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read and validate one shard (its JSON file and the safetensors file beside it).

    Raises:
        DatasetError: On a missing or unreadable file, a wrong format, a missing key or
            tensor, a wrong dtype or shape, or samples that do not match the episode list.
    """
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    json_path = Path(json_path)
    st_path = json_path.with_suffix(".safetensors")
    try:
        meta = json.loads(json_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{json_path}: unreadable shard metadata ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise DatasetError(f"{json_path}: format: expected {FORMAT!r}, got {got!r}")
    for key in ("task", "episodes", "image_size"):
        if key not in meta:
            raise DatasetError(f"{json_path}: missing key {key!r}")
    if not st_path.is_file():
        raise DatasetError(f"{st_path}: missing (the tensors of {json_path.name})")
    try:
        tensors = load_file(str(st_path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise DatasetError(f"{st_path}: not a readable safetensors file ({exc})") from exc
    _check_tensors(st_path, tensors, meta)
    _check_episodes(json_path, meta, tensors)
    return meta, tensors


def _check_tensors(path: Path, tensors: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    n = None
    for key, (dtype, ndim) in TENSORS.items():
        if key not in tensors:
            raise DatasetError(f"{path}: missing tensor {key!r}")
        t = tensors[key]
        if t.dtype != dtype or t.ndim != ndim:
            raise DatasetError(
                f"{path}: {key}: expected {np.dtype(dtype).name} with {ndim} dims, "
                f"got {t.dtype.name} {list(t.shape)}"
            )
        n = t.shape[0] if n is None else n
        if t.shape[0] != n:
            raise DatasetError(f"{path}: {key}: expected {n} rows like 'frames', got {t.shape[0]}")
    h, w = (int(v) for v in meta["image_size"])
    if tensors["frames"].shape[1:] != (h, w, 3):
        raise DatasetError(
            f"{path}: frames: expected [N, {h}, {w}, 3] (image_size), "
            f"got {list(tensors['frames'].shape)}"
        )
    if tensors["z"].shape[2] != 3 or not np.isfinite(tensors["z"]).all():
        raise DatasetError(f"{path}: z: expected finite [N, T, 3], got {list(tensors['z'].shape)}")
    for key in ("stop", "keep"):
        if tensors[key].size and tensors[key].max() > 1:
            raise DatasetError(f"{path}: {key}: expected 0/1 values, got max {tensors[key].max()}")
    for key in ("apos", "opos"):
        if tensors[key].size and tensors[key].min() < 0:
            raise DatasetError(f"{path}: {key}: expected indices >= 0, got {tensors[key].min()}")


def _check_episodes(path: Path, meta: dict[str, Any], tensors: dict[str, np.ndarray]) -> None:
    episodes = meta["episodes"]
    if not isinstance(episodes, list):
        raise DatasetError(f"{path}: episodes: expected a list, got {type(episodes).__name__}")
    for i, ep in enumerate(episodes):
        missing = [k for k in EPISODE_KEYS if k not in ep]
        if missing:
            raise DatasetError(f"{path}: episodes[{i}]: missing keys {missing}")
    ep_idx, step = tensors["episode"], tensors["step"]
    if ep_idx.size and (ep_idx.min() < 0 or ep_idx.max() >= len(episodes)):
        raise DatasetError(
            f"{path}: episode: expected indices in [0, {len(episodes)}), "
            f"got {ep_idx.min()}..{ep_idx.max()}"
        )
    if ep_idx.size and (np.diff(ep_idx) < 0).any():
        raise DatasetError(f"{path}: episode: expected each episode's samples contiguous, in order")
    counts = np.bincount(ep_idx, minlength=len(episodes))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    expected = np.arange(len(ep_idx)) - np.repeat(starts, counts)  # 0, 1, ... per episode
    if not np.array_equal(step, expected):
        bad = int(np.flatnonzero(step != expected)[0])
        raise DatasetError(
            f"{path}: step: expected consecutive steps from 0 per episode; sample {bad} of "
            f"episode {ep_idx[bad]} has step {step[bad]}, expected {expected[bad]}"
        )
    for i, ep in enumerate(episodes):
        if int(ep["num_samples"]) != counts[i]:
            raise DatasetError(
                f"{path}: episodes[{i}].num_samples: expected {counts[i]} (samples stored), "
                f"got {ep['num_samples']}"
            )


# --- the dataset ----------------------------------------------------------------------------


@dataclass
class ExpertDataset:
    """Every shard of a data directory, concatenated in shard order (task, then index).

    Attributes:
        frames: ``[N, H, W, 3]`` uint8 observation at each decision.
        z: ``[N, T, 3]`` float32 oracle chunks.
        apos: ``[N]`` int32 affordance pointing labels.
        opos: ``[N]`` int32 object pointing labels.
        stop: ``[N]`` uint8 stop labels (on an expert episode's last sample only; in DAgger
            data also where the policy drove on past the oracle's stop).
        keep: ``[N]`` uint8, 0 for history-only states.
        episode_id: ``[N]`` int32 global episode index (into ``episodes``).
        step: ``[N]`` int32 decision index within the episode.
        episodes: Per-episode metadata (the shard's entries plus ``task`` and ``shard``).
        task_of_sample: ``[N]`` str task family of each sample.
        shards: The shard JSON files read.
    """

    frames: np.ndarray
    z: np.ndarray
    apos: np.ndarray
    opos: np.ndarray
    stop: np.ndarray
    keep: np.ndarray
    episode_id: np.ndarray
    step: np.ndarray
    episodes: list[dict[str, Any]]
    task_of_sample: np.ndarray
    shards: list[Path] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._start = np.zeros(len(self.episodes), dtype=np.int64)  # first sample per episode
        if len(self.episode_id):
            first = np.flatnonzero(np.diff(self.episode_id, prepend=-1) != 0)
            self._start[self.episode_id[first]] = first

    def __len__(self) -> int:
        return int(self.z.shape[0])

    @property
    def tasks(self) -> list[str]:
        """Task families present, in order of first appearance."""
        return list(dict.fromkeys(ep["task"] for ep in self.episodes))

    @classmethod
    def load(cls, data_dir: str | Path) -> ExpertDataset:
        """Read every shard of ``data_dir`` (validated; see :func:`read_shard`).

        Raises:
            FileNotFoundError: The directory does not exist.
            DatasetError: It holds no shard, a shard is malformed, a safetensors file has no
                JSON beside it, or shards disagree on image size or chunk horizon.
        """
        data_dir = Path(data_dir)
        paths = shard_paths(data_dir)
        orphans = [
            p
            for p in sorted(data_dir.glob("shard_*.safetensors"))
            if not p.with_suffix(".json").is_file()
        ]
        if orphans:
            raise DatasetError(f"{orphans[0]}: no shard metadata {orphans[0].stem}.json beside it")
        if not paths:
            raise DatasetError(f"{data_dir}: no shards (shard_<task>_<k>.json) found")
        parts: dict[str, list[np.ndarray]] = {k: [] for k in TENSORS}
        episodes: list[dict[str, Any]] = []
        tasks: list[np.ndarray] = []
        ref = None
        for path in paths:
            meta, t = read_shard(path)
            shape = (t["frames"].shape[1:], t["z"].shape[1:])
            ref = ref or (shape, path)
            if shape != ref[0]:
                raise DatasetError(
                    f"{path}: frames/z: expected per-sample shapes {ref[0]} like {ref[1].name}, "
                    f"got {shape}"
                )
            for k in TENSORS:
                parts[k].append(t[k])
            parts["episode"][-1] = (t["episode"] + len(episodes)).astype(np.int32)
            tasks.append(np.full(len(t["z"]), meta["task"]))
            task, name = meta["task"], path.name
            episodes += [{**ep, "task": task, "shard": name} for ep in meta["episodes"]]
        _warn_duplicate_seeds(episodes)
        cat = {k: np.concatenate(v) for k, v in parts.items()}
        return cls(
            frames=cat["frames"],
            z=cat["z"],
            apos=cat["apos"],
            opos=cat["opos"],
            stop=cat["stop"],
            keep=cat["keep"],
            episode_id=cat["episode"],
            step=cat["step"],
            episodes=episodes,
            task_of_sample=np.concatenate(tasks).astype(str),
            shards=paths,
        )

    def history(self, index: int) -> np.ndarray:
        """Global indices of the samples of ``index``'s episode up to and including it.

        Returns:
            ``[step[index] + 1]`` int64 indices, in step order (the last is ``index``).
        """
        if not 0 <= index < len(self):
            raise IndexError(f"index: expected 0 <= index < {len(self)}, got {index}")
        start = self._start[self.episode_id[index]]
        return np.arange(start, index + 1)

    def episode_of(self, index: int) -> dict[str, Any]:
        """Metadata of the episode sample ``index`` belongs to."""
        return self.episodes[int(self.episode_id[index])]

    def instruction_of(self, index: int) -> str:
        """The instruction of sample ``index``'s episode."""
        return str(self.episode_of(index)["instruction"])


def _warn_duplicate_seeds(episodes: list[dict[str, Any]]) -> None:
    seen: dict[tuple[str, int], str] = {}
    for ep in episodes:
        key = (ep["task"], int(ep["seed"]))
        if key in seen:
            warnings.warn(
                f"{ep['shard']}: {key[0]} episode seed {key[1]} also in {seen[key]} "
                "(collect later rounds with another --seed offset)",
                stacklevel=3,
            )
            return
        seen[key] = ep["shard"]


# --- summary --------------------------------------------------------------------------------


def summarize(data_dir: str | Path) -> dict[str, Any]:
    """Counts per task of a data directory, from the JSON files and the label tensors only.

    Returns:
        ``{"dir", "samples", "train_samples", "stop_share", "samples_per_s", "tasks": {task:
        {"episodes", "samples", "train_samples", "stop_samples", "stop_share",
        "episodes_run", "oracle_sr", "dropped_failed", "dropped_unseen", "dropped_empty",
        "unsampleable", "last_dropped"}}}``;
        ``stop_share`` is over training samples before any weighting, ``oracle_sr`` the
        success rate of the oracle-driven episodes run (None if there were none).
    """
    from safetensors import safe_open

    tasks: dict[str, dict[str, Any]] = {}
    elapsed = 0.0
    for path in shard_paths(data_dir):
        meta = json.loads(path.read_text())
        with safe_open(str(path.with_suffix(".safetensors")), framework="np") as f:
            stop, keep = f.get_tensor("stop"), f.get_tensor("keep")
        t = tasks.setdefault(
            meta["task"],
            dict.fromkeys(
                ["episodes", "samples", "train_samples", "stop_samples", "episodes_run"]
                + ["oracle_runs", "oracle_successes", "dropped_failed", "dropped_unseen"]
                + ["dropped_empty", "unsampleable", "last_dropped"],
                0,
            ),
        )
        qc = meta.get("qc", {})
        t["episodes"] += len(meta["episodes"])
        t["samples"] += len(stop)
        t["train_samples"] += int(keep.sum())
        t["stop_samples"] += int((stop & keep).sum())
        for key in (
            "episodes_run",
            "dropped_failed",
            "dropped_unseen",
            "dropped_empty",
            "unsampleable",
        ):
            t[key] += int(qc.get(key, 0))
        t["last_dropped"] += int(qc.get("last_dropped", 0))
        if qc.get("actor") == "oracle":
            t["oracle_runs"] += int(qc.get("episodes_run", 0))
            t["oracle_successes"] += int(qc.get("successes", 0))
        elapsed += float(qc.get("elapsed_s", 0.0))
    for t in tasks.values():
        t["stop_share"] = t["stop_samples"] / max(1, t["train_samples"])
        runs, succ = t.pop("oracle_runs"), t.pop("oracle_successes")
        t["oracle_sr"] = succ / runs if runs else None
    samples = sum(t["samples"] for t in tasks.values())
    train = sum(t["train_samples"] for t in tasks.values())
    return {
        "dir": str(data_dir),
        "samples": samples,
        "train_samples": train,
        "stop_share": sum(t["stop_samples"] for t in tasks.values()) / max(1, train),
        "samples_per_s": samples / elapsed if elapsed > 0 else None,
        "tasks": tasks,
    }
