"""Expert data collection: oracle (or DAgger) episodes, quality control, shards on disk.

``collect`` runs episodes of each task family over the train scenes with the paper's
per-episode camera randomisation. The oracle labels every visited state (chunk ``z``,
pointing indices, stop); the actor is the oracle itself, or in DAgger mode a given policy
(the labels stay the oracle's). Episodes pass the paper's quality control
(:func:`quality_control`) and are written, about ``shard_episodes`` per file, in the format
of :mod:`learner.sft.data`.

Offers:
    collect: episodes -> shards in a directory; returns the directory.
    quality_control: the per-episode filter and stop rule, a pure function.
    pack_shard: quality-controlled episodes -> the JSON part and tensors of a shard.
    Episode: one recorded episode (labels, frames, metadata).
    episode_seed: the seed of episode ``i`` of a task under a seed offset.
    Policy: the actor callable of DAgger mode.
"""

from __future__ import annotations

import re
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from learner.sft.data import FORMAT, shard_paths, write_shard
from rl_service.config import NavrlConfig
from rl_service.families import FAMILIES, family_names, get_family
from rl_service.interfaces import EpisodeSamplingError
from rl_service.runtime.progress import eta_s, format_duration, report_progress

__all__ = [
    "SEED_STRIDE",
    "STOP_TASKS",
    "TASK_ORDER",
    "Episode",
    "Policy",
    "collect",
    "collect_parallel",
    "free_seed_offset",
    "episode_seed",
    "pack_shard",
    "quality_control",
]

TASK_ORDER = family_names()  # the registry's order fixes each family's episode seeds
STOP_TASKS = tuple(f.name for f in FAMILIES if f.needs_target_seen)  # the target filter
STATUS_EVERY_S = 10.0  # s: the parent's progress lines per family (not on a terminal)
SEED_STRIDE = 10_000_000  # episode seeds of task j are j * SEED_STRIDE + seed + i

Policy = Callable[[dict[str, Any], dict[str, Any], Any], dict[str, Any]]
"""``policy(obs, info, env) -> {"waypoints": [T, 3], "stop": 0|1}``; ``info`` has the oracle."""


@dataclass
class Episode:
    """One recorded episode: the state and the oracle's labels at each decision.

    Attributes:
        meta: ``scene_id``, ``scene_type``, ``seed``, ``instruction``, ``instruction_type``,
            ``success``, ``num_steps``, ``actor``; quality control adds ``target_seen``,
            ``num_samples`` and ``last_dropped``.
        frames: ``[S, H, W, 3]`` uint8 observation at each decision.
        z: ``[S, T, 3]`` float32 oracle chunks.
        apos: ``[S]`` int32 affordance labels.
        opos: ``[S]`` int32 object labels.
        stop: ``[S]`` uint8 oracle stop labels.
        keep: ``[S]`` uint8 training-sample mask (all ones until quality control).
    """

    meta: dict[str, Any]
    frames: np.ndarray
    z: np.ndarray
    apos: np.ndarray
    opos: np.ndarray
    stop: np.ndarray
    keep: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.keep is None:
            self.keep = np.ones(len(self.z), np.uint8)

    def __len__(self) -> int:
        return int(self.z.shape[0])


def quality_control(
    ep: Episode, task: str, num_cells: int, expert: bool = True
) -> tuple[Episode | None, str]:
    """The paper's quality control for one episode.

    Rules, in order:

    1. ``target_seen`` = the object label ``opos`` is a grid cell (``< num_cells``) at some
       visited state. VLN and ObjectNav episodes that never see their target are removed.
    2. With the oracle acting (``expert``), failed episodes are removed: expert data are
       successes. In DAgger mode every episode is kept (the labels are the oracle's).
    3. Stop supervision only with the target visible, and in expert data only at the final
       frame: a stop label on the last decision whose ``opos`` is not a grid cell drops that
       last sample (``last_dropped``). An oracle stop label before the last decision (DAgger
       data only: the policy drove on where the oracle would stop) stays a stop sample when
       the target is visible there, the correction DAgger is for; without it the state is
       kept as history only (``keep = 0``). Applied to every task (the tracking oracle never
       stops, so there it changes nothing).

    Args:
        ep: The recorded episode (not modified).
        task: Its task family.
        num_cells: Pointing grid cells ``H_g W_g``.
        expert: The oracle was the actor.

    Returns:
        ``(episode, "")`` with the rules applied, or ``(None, reason)`` with reason
        ``"unseen"``, ``"failed"`` or ``"empty"``.
    """
    meta = dict(ep.meta)
    meta["target_seen"] = bool((ep.opos < num_cells).any())
    if task in STOP_TASKS and not meta["target_seen"]:
        return None, "unseen"
    if expert and not meta["success"]:
        return None, "failed"
    stop, keep = ep.stop.astype(np.uint8).copy(), ep.keep.astype(np.uint8).copy()
    n = len(ep)
    early = np.flatnonzero(stop[: n - 1])
    if not expert:  # the oracle's stop where the policy drove on: kept where it can point
        early = early[ep.opos[early] >= num_cells]
    stop[early], keep[early] = 0, 0
    cut = n
    if n and stop[-1] and ep.opos[-1] >= num_cells:
        cut = n - 1
    meta["last_dropped"] = cut < n
    meta["num_samples"] = cut
    if cut == 0 or not keep[:cut].any():
        return None, "empty"
    return (
        Episode(
            meta,
            ep.frames[:cut],
            ep.z[:cut],
            ep.apos[:cut],
            ep.opos[:cut],
            stop[:cut],
            keep[:cut],
        ),
        "",
    )


def episode_seed(task: str, seed: int, i: int) -> int:
    """Seed of episode ``i`` of ``task`` under offset ``seed``: distinct across tasks.

    ``TASK_ORDER.index(task) * SEED_STRIDE + seed + i``; the env's rotation puts it in scene
    ``episode seed % num_scenes``. Calls with the offsets ``0, n, 2n, ...`` (``n`` episodes
    each) never repeat a seed.
    """
    return TASK_ORDER.index(task) * SEED_STRIDE + seed + i


def _scene_order(task: str, seed: int, n: int, num_scenes: int) -> list[int]:
    """Episode indices ``0..n-1`` grouped by scene, so each scene is built once per task."""
    return sorted(range(n), key=lambda i: (episode_seed(task, seed, i) % num_scenes, i))


def _run_episode(env: Any, seed: int, policy: Policy | None) -> Episode:
    obs, info = env.reset(seed=seed)
    meta = {
        "scene_id": info["scene_id"],
        "scene_type": str(info["scene_type"]),
        "seed": int(seed),
        "instruction": obs["instruction"],
        "instruction_type": str(info["episode_type"]),
        "actor": "oracle" if policy is None else "policy",
    }
    frames, z, apos, opos, stop = [], [], [], [], []
    while True:
        o = info["oracle"]  # the oracle labels every visited state
        frames.append(np.array(obs["rgb"], dtype=np.uint8, copy=True))  # [H, W, 3]
        z.append(np.array(o["z"], dtype=np.float32))  # [T, 3]
        apos.append(o["apos"])
        opos.append(o["opos"])
        stop.append(bool(o["stop"]))
        if policy is None:
            action = {"waypoints": o["waypoints"], "stop": int(o["stop"])}
        else:
            action = policy(obs, info, env)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    meta["success"] = bool(info["metrics"].get("success", 0.0))
    meta["num_steps"] = len(z)
    return Episode(
        meta,
        np.stack(frames),  # [S, H, W, 3]
        np.stack(z),  # [S, T, 3]
        np.asarray(apos, np.int32),
        np.asarray(opos, np.int32),
        np.asarray(stop, np.uint8),
    )


class _ShardWriter:
    """Buffers kept episodes of one task and writes a shard every ``per_shard`` of them."""

    def __init__(self, out_dir: Path, task: str, per_shard: int, actor: str) -> None:
        self.out_dir, self.task, self.per_shard, self.actor = out_dir, task, per_shard, actor
        taken = [int(p.stem.rsplit("_", 1)[1]) for p in shard_paths(out_dir, task)]
        self.k = max(taken, default=-1) + 1  # append after the shards already there
        self.episodes: list[Episode] = []
        self._reset_qc()

    def _reset_qc(self) -> None:
        self.qc: dict[str, Any] = {
            "actor": self.actor,
            "episodes_run": 0,
            "successes": 0,
            "dropped_failed": 0,
            "dropped_unseen": 0,
            "dropped_empty": 0,
            "unsampleable": 0,
            "last_dropped": 0,
            "decisions": 0,
            "elapsed_s": 0.0,
            "seed_range": None,
        }

    def add(self, raw: Episode, kept: Episode | None, reason: str, elapsed: float) -> None:
        qc = self.qc
        qc["episodes_run"] += 1
        qc["successes"] += int(raw.meta["success"])
        qc["decisions"] += len(raw)
        qc["elapsed_s"] += elapsed
        s = raw.meta["seed"]
        lo, hi = qc["seed_range"] or (s, s + 1)
        qc["seed_range"] = [min(lo, s), max(hi, s + 1)]
        if kept is None:
            qc[f"dropped_{reason}"] += 1
        else:
            qc["last_dropped"] += int(kept.meta["last_dropped"])
            self.episodes.append(kept)
        if len(self.episodes) >= self.per_shard:
            self.flush()

    def skip(self, why: str) -> None:
        """A seed whose episode could not be sampled: counted, warned about, not run."""
        self.qc["unsampleable"] += 1
        print(f"\ncollect {self.task}: skipped a seed: {why}", file=sys.stderr)

    def flush(self) -> None:
        if not self.episodes:
            return
        meta, tensors = pack_shard(self.task, self.episodes, self.qc)
        write_shard(self.out_dir / f"shard_{self.task}_{self.k}", meta, tensors)
        self.k += 1
        self.episodes = []
        self._reset_qc()


def pack_shard(
    task: str, episodes: Sequence[Episode], qc: dict[str, Any] | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The JSON part and the tensors of one shard of quality-controlled episodes.

    Args:
        task: Task family of every episode.
        episodes: Episodes returned by :func:`quality_control`, in order.
        qc: Collection counts to record (``None``: none).

    Returns:
        ``(meta, tensors)`` for :func:`learner.sft.data.write_shard`.
    """
    if not episodes:
        raise ValueError("episodes: expected at least one episode for a shard, got none")
    eps = list(episodes)
    tensors = {
        "frames": np.concatenate([e.frames for e in eps]),  # [N, H, W, 3]
        "z": np.concatenate([e.z for e in eps]),  # [N, T, 3]
        "apos": np.concatenate([e.apos for e in eps]),
        "opos": np.concatenate([e.opos for e in eps]),
        "stop": np.concatenate([e.stop for e in eps]),
        "keep": np.concatenate([e.keep for e in eps]),
        "episode": np.concatenate([np.full(len(e), j, np.int32) for j, e in enumerate(eps)]),
        "step": np.concatenate([np.arange(len(e), dtype=np.int32) for e in eps]),
    }
    meta = {
        "task": task,
        "image_size": list(eps[0].frames.shape[1:3]),
        "episodes": [{**e.meta, "num_samples": len(e)} for e in eps],
        "qc": dict(qc or {}),
    }
    return meta, tensors


def _used_seed_ranges(out_dir: Path, task: str) -> list[tuple[int, int, str]]:
    import json

    out = []
    for p in shard_paths(out_dir, task):
        meta = json.loads(p.read_text())
        if meta.get("format") == FORMAT and meta.get("qc", {}).get("seed_range"):
            lo, hi = meta["qc"]["seed_range"]
            out.append((int(lo), int(hi), p.name))
    return out


def free_seed_offset(
    out_dir: str | Path, tasks: Sequence[str], n: int, start: int, step: int = 100_000
) -> int:
    """The first seed offset ``start + k * step`` that no shard in ``out_dir`` has used.

    Free means: for none of ``tasks`` do its ``n`` episode seeds overlap a recorded range.
    DAgger rounds pick their offsets so, and a rerun on the same folder appends.
    """
    offset = start
    while any(_overlap(Path(out_dir), t, offset, n) for t in tasks):
        offset += step
    return offset


def _overlap(out_dir: Path, task: str, seed: int, n: int) -> tuple[int, int, str] | None:
    """The first recorded seed range of ``task`` that episodes ``seed .. seed + n`` reuse."""
    a, b = episode_seed(task, seed, 0), episode_seed(task, seed, n)
    return next(
        ((lo, hi, f) for lo, hi, f in _used_seed_ranges(out_dir, task) if a < hi and lo < b), None
    )


def collect(
    cfg: NavrlConfig,
    out_dir: str | Path,
    tasks: Sequence[str] = TASK_ORDER,
    episodes_per_task: int | None = None,
    split: str = "train",
    seed: int = 0,
    policy: Policy | None = None,
    progress: bool = True,
    shard_episodes: int = 100,
) -> Path:
    """Run labelled episodes and write quality-controlled shards into ``out_dir``.

    Episodes spread over ``cfg.learner.sft.train_scenes`` scenes of ``split`` with camera
    randomisation; episode ``i`` of a task has seed :func:`episode_seed` ``(task, seed, i)``.
    Shards are appended after any already in ``out_dir``; reusing a seed already recorded
    there for the task is an error (give another ``seed`` offset).

    Args:
        cfg: Config (sim, tokens, ``learner.sft.episodes_per_task`` and ``train_scenes``).
        out_dir: Data directory (created).
        tasks: Task families to run.
        episodes_per_task: Episodes run per task (before quality control); default
            ``cfg.learner.sft.episodes_per_task``.
        split: Scene split.
        seed: Seed offset (``0 <= seed``, ``seed + episodes < SEED_STRIDE``).
        policy: DAgger actor ``policy(obs, info, env) -> action dict``; None: the oracle acts.
        progress: A progress line on stderr.
        shard_episodes: Kept episodes per shard.

    Returns:
        ``out_dir``.
    """
    import gymnasium as gym

    unknown = [t for t in tasks if t not in TASK_ORDER]
    if unknown or not tasks:
        raise ValueError(f"tasks: expected a non-empty subset of {list(TASK_ORDER)}, got {tasks}")
    n = cfg.learner.sft.episodes_per_task if episodes_per_task is None else episodes_per_task
    if n < 1 or seed < 0 or seed + n > SEED_STRIDE:
        raise ValueError(
            f"episodes/seed: expected episodes >= 1 and 0 <= seed, seed + episodes <= "
            f"{SEED_STRIDE}, got episodes={n}, seed={seed}"
        )
    if not re.fullmatch(r"[a-z_]+", split):
        raise ValueError(f"split: expected a split name like 'train', got {split!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for task in tasks:
        if (hit := _overlap(out_dir, task, seed, n)) is not None:
            lo, hi, name = hit
            a, b = episode_seed(task, seed, 0), episode_seed(task, seed, n)
            raise ValueError(
                f"seed: {task} episode seeds [{a}, {b}) overlap [{lo}, {hi}) of {name}; "
                f"pass another seed offset (e.g. {hi - episode_seed(task, 0, 0)})"
            )
    num_cells = cfg.tokens.grid_rows * cfg.tokens.grid_cols
    actor = "oracle" if policy is None else "policy"
    total, done, samples, t_start = n * len(tasks), 0, 0, time.perf_counter()
    for task in tasks:
        env = gym.make(  # by id: the learner imports no simulator module
            get_family(task).gym_entry,
            split=split,
            num_scenes=cfg.learner.sft.train_scenes,
            oracle_labels=True,
            config=cfg,  # the camera: sim.randomize_camera, as the pool, the fleet and eval
        ).unwrapped
        writer = _ShardWriter(out_dir, task, shard_episodes, actor)
        task_done, task_samples = 0, 0
        report_progress(task, 0, n, "episodes")  # the parent's rate starts here, after set-up
        try:
            for i in _scene_order(task, seed, n, cfg.learner.sft.train_scenes):
                t0 = time.perf_counter()
                try:
                    raw = _run_episode(env, episode_seed(task, seed, i), policy)
                except EpisodeSamplingError as exc:
                    writer.skip(str(exc))
                    raw = None
                if raw is not None:
                    kept, reason = quality_control(raw, task, num_cells, expert=policy is None)
                    writer.add(raw, kept, reason, time.perf_counter() - t0)
                    task_samples += len(kept) if kept is not None else 0
                done, task_done = done + 1, task_done + 1
                report_progress(task, task_done, n, "episodes", f"samples {task_samples}")
                if progress:
                    now = time.perf_counter()
                    eta = eta_s((t_start, 0), (now, done), total, now)
                    print(
                        f"\rcollect {task}: episodes {done}/{total}, samples "
                        f"{samples + task_samples} ({60 * done / (now - t_start):.1f} episodes/min"
                        f", ETA {format_duration(eta) if eta is not None else '?'})",
                        end="",
                        file=sys.stderr,
                        flush=True,
                    )
            writer.flush()
            samples += task_samples
        finally:
            env.close()
    if progress:
        print(file=sys.stderr)
    return out_dir


def collect_parallel(
    cfg: NavrlConfig,
    out_dir: str | Path,
    tasks: Sequence[str] = TASK_ORDER,
    episodes_per_task: int | None = None,
    seed: int = 0,
    workers: int = 1,
    progress: bool = True,
    policy: tuple[str | Path, str | Path] | None = None,
) -> Path:
    """:func:`collect` with the task families in up to ``workers`` processes at once.

    Each worker is a subprocess running :func:`learner.entrypoints.collect_part` on the same config
    (written as YAML into ``out_dir``); they write disjoint shard names. A failing worker
    fails the call with its exit status and the tail of its stderr; the shards the others
    wrote stay. ``workers <= 1`` (or one task) runs :func:`collect` in this process.

    Args:
        cfg: Config, as :func:`collect`.
        out_dir: Data directory (shards appended).
        tasks: Task families, one subprocess each.
        episodes_per_task: Episodes per task (default ``learner.sft.episodes_per_task``).
        seed: Episode seed offset, as :func:`collect`.
        progress: Progress lines on stderr.
        workers: Subprocesses at once (one task family each).
        policy: ``(checkpoint, tokenizer)``: DAgger mode, the checkpoint acts
            (:func:`learner.eval.agent.load_dagger_actor`: ``learner.sft.dagger_greedy``,
            sampler seeded by ``seed``) and the oracle labels; None: the oracle acts.
    """
    from rl_service.runtime.child import FunctionSpec
    from rl_service.runtime.parallel import run_per_task

    if workers <= 1 or len(tasks) <= 1:
        from learner.eval.agent import load_dagger_actor

        actor = None if policy is None else load_dagger_actor(cfg, *policy, seed)
        return collect(
            cfg, out_dir, tasks, episodes_per_task, seed=seed, policy=actor, progress=progress
        )
    out_dir = Path(out_dir)

    def spec_of(task: str, config: Path) -> FunctionSpec:
        kwargs = {"config": str(config), "out_dir": str(out_dir), "task": task, "seed": seed}
        kwargs["episodes_per_task"] = episodes_per_task
        kwargs["policy"] = None if policy is None else [str(policy[0]), str(policy[1])]
        return FunctionSpec("learner.entrypoints.collect_part", kwargs)

    run_per_task(cfg, out_dir, tasks, spec_of, workers, "collect", progress, STATUS_EVERY_S)
    return out_dir
