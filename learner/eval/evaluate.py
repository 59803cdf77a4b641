"""Evaluation runs: a policy in the simulator, one record per episode, per task family.

Episodes are seeds ``0..n-1`` of the split's scene rotation, so every policy meets the same
episodes, each ``samples`` times (sample index ``k``); :mod:`learner.eval.tables` turns the
records (one per episode and sample) into the paper's tables and the scene-clustered
standard errors. A sampling agent's draws are keyed by (family, episode, sample, decision),
so two policies meet the same random numbers on the same rows (:func:`episode_key`). The
camera follows ``sim.randomize_camera``, the setting the pool and the fleet use. The families
and their envs come from :data:`rl_service.families.FAMILIES`; envs are made from their
Gymnasium ids (``sim_worker:navrl/VLN-v0`` ...), so the learner depends on no simulator
module.

Offers:
    ENV_IDS, episode_key, run_episodes, run_agent, run_parallel (one process per family)
    with eval_spec, run_families (either).
"""

from __future__ import annotations

import json
import sys
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from rl_service.families import FAMILIES, family_names, get_family
from rl_service.interfaces import EpisodeSamplingError
from rl_service.runtime.child import FunctionSpec
from rl_service.runtime.progress import report_progress

__all__ = ["ENV_IDS", "SAMPLES_PER_EPISODE", "episode_key", "eval_spec", "run_agent"]
__all__ += ["run_episodes", "run_families", "run_parallel"]

ENV_IDS = {f.name: f.gym_entry for f in FAMILIES}  # family name -> ``gymnasium.make`` id
SAMPLES_PER_EPISODE = 4  # count: ``navrl eval --sample``'s rollouts per episode by default


def episode_key(task: str, seed: int, sample: int) -> tuple[int, int, int]:
    """The noise key of one evaluation rollout: ``(crc32(family), episode seed, sample)``.

    A sampling agent keys its draws by ``(its seed, *this key, decision step, position)``
    (:class:`learner.eval.agent.PolicyAgent`), so every arm evaluated with the same seed
    meets the same random numbers on the same (family, episode, sample).
    """
    return zlib.crc32(task.encode()), int(seed), int(sample)


def run_episodes(
    task: str,
    act: Callable[[dict, dict], dict],
    begin: Callable[[dict, tuple[int, ...]], None],
    cfg,
    split: str = "val_unseen",
    episodes: int = 50,
    num_scenes: int = 25,
    seed_offset: int = 0,
    progress: bool = True,
    samples: int = 1,
) -> list[dict[str, Any]]:
    """Run ``episodes`` episodes of one task, ``samples`` times each; one record per rollout.

    The env's camera follows ``sim.randomize_camera``, as the pool's and training's do, so an
    episode seed is the same episode here as there.

    Args:
        task: A task family (:func:`rl_service.families.family_names`).
        act: ``act(obs, info) -> action`` for the env.
        begin: ``begin(obs, key)`` with the first observation of each rollout and its noise
            key (:func:`episode_key`; agents reset there).
        cfg: Config passed to the env.
        split: Scene split.
        episodes: Episodes (seeds ``seed_offset .. seed_offset + episodes - 1``); a seed that
            makes no valid episode in its scene is skipped (named on stderr), so fewer
            records may come back.
        num_scenes: Scenes in the rotation.
        seed_offset: First seed.
        progress: Progress line on stderr.
        samples: Rollouts per episode (sample index ``k = 0..samples-1`` in the record).

    Returns:
        Records in (seed, k) order: ``family``, ``seed`` (the episode seed), ``sample`` (k),
        ``scene_id``, ``scene_type``, ``episode_type``, the episode's metrics (``success``,
        ``steps``, ...) and ``reward`` (the terminal reward).
    """
    if samples < 1:
        raise ValueError(f"samples: expected >= 1, got {samples}")
    entry = get_family(task).gym_entry  # by id: Gymnasium imports the simulator
    env = gym.make(entry, split=split, num_scenes=num_scenes, config=cfg).unwrapped
    records, skipped = [], []
    report_progress(task, 0, episodes, "episodes")  # to a parent run_per_task, if any
    for n in range(episodes):
        seed = seed_offset + n
        for k in range(samples):
            try:
                obs, info = env.reset(seed=seed)
            except EpisodeSamplingError as exc:  # the same seeds for every agent: comparable
                skipped.append(f"seed {seed} ({exc})")
                break
            begin(obs, episode_key(task, seed, k))
            meta = {
                "family": task,
                "seed": seed,
                "sample": k,
                "scene_id": info["scene_id"],
                "scene_type": info["scene_type"],
                "episode_type": info["episode_type"],
            }
            while True:
                obs, _, term, trunc, info = env.step(act(obs, info))
                if term or trunc:
                    break
            reward = info["reward_terms"]["reward_total"]
            records.append({**meta, **info["metrics"], "reward": reward})
        sr = np.mean([r["success"] for r in records]) if records else float("nan")
        note = f"SR {sr:.3f}" + (f", {len(skipped)} skipped" if skipped else "")
        report_progress(task, n + 1, episodes, "episodes", note)
        if progress:
            print(f"\r{task} {n + 1}/{episodes} {note}", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    if skipped:
        print(f"{task}: skipped unsampleable {', '.join(skipped)}", file=sys.stderr)
    env.close()
    return records


def run_agent(
    agent,
    cfg,
    tasks=None,
    split: str = "val_unseen",
    episodes: int = 50,
    num_scenes: int = 25,
    progress: bool = True,
    samples: int = 1,
) -> dict[str, list[dict[str, Any]]]:
    """:func:`run_episodes` of an agent on each task, by task.

    The agent is a :class:`~learner.eval.agent.PolicyAgent` or
    :class:`~learner.eval.agent.RandomAgent`: ``reset(instruction, key)`` at each rollout's
    start (``key``: :func:`episode_key`), ``act(obs) -> (action, ids)`` per decision.
    ``tasks`` None: every family of the registry.
    """
    tasks = family_names() if tasks is None else tasks
    return {
        t: run_episodes(
            t,
            lambda obs, info: agent.act(obs)[0],
            lambda obs, key: agent.reset(obs["instruction"], key),
            cfg,
            split,
            episodes,
            num_scenes,
            progress=progress,
            samples=samples,
        )
        for t in tasks
    }


def eval_spec(
    tokenizer: str | Path,
    checkpoint: str | Path | None = None,
    split: str = "val_unseen",
    episodes: int = 50,
    scenes: int = 25,
    sample: bool = False,
    seed: int = 0,
    samples: int = 1,
) -> Callable[[str, Path, Path], FunctionSpec]:
    """The ``spec_of`` of :func:`run_parallel`: one family's :func:`learner.entrypoints.eval_part`.

    ``checkpoint`` None evaluates the uniform-random token baseline.
    """

    def spec_of(task: str, config: Path, out: Path) -> FunctionSpec:
        kwargs = {"config": str(config), "task": task, "out": str(out)}
        kwargs |= {"tokenizer": str(tokenizer), "split": split, "episodes": episodes}
        kwargs |= {"checkpoint": None if checkpoint is None else str(checkpoint)}
        random = checkpoint is None  # the baseline: argmax of nothing, seed 0 (as --random)
        kwargs |= {"scenes": scenes, "sample": sample and not random, "seed": 0 if random else seed}
        kwargs |= {"samples": samples}
        return FunctionSpec("learner.entrypoints.eval_part", kwargs)

    return spec_of


def run_parallel(
    cfg,
    out: str | Path,
    tasks,
    spec_of: Callable[[str, Path, Path], FunctionSpec],
    workers: int,
    progress: bool = True,
    status_every_s: float | None = 10.0,
) -> dict[str, list[dict[str, Any]]]:
    """The records of each task family from its own process (:func:`eval_spec`).

    The families are independent (their own envs and seeds), so they run side by side, at
    most ``workers`` at a time with the cores shared between them
    (:func:`rl_service.runtime.parallel.run_per_task`); the records are those a single process
    gives. Each process writes its report into a part folder under ``out``, removed once read.

    Args:
        cfg: The resolved config (handed to every process).
        out: The report folder.
        tasks: Task families.
        spec_of: ``spec_of(task, config_path, part_folder)``: what the process of one
            family runs (:func:`eval_spec`).
        workers: Processes at once.
        progress: Each family's progress (:class:`rl_service.runtime.progress.ProgressBoard`).
        status_every_s: Not on a terminal: at most this often, a line per family whose
            progress changed (episodes done, rate, ETA, SR so far); None: start and finish
            only.

    Raises:
        rl_service.runtime.parallel.WorkerFailed: A family's process failed (named, with its
            stderr).
    """
    import shutil

    from rl_service.runtime.parallel import run_per_task

    out = Path(out)
    part = {t: out / f".part-{t}" for t in tasks}
    run_per_task(
        cfg, out, tasks, lambda t, config: spec_of(t, config, part[t]), workers, "eval",
        progress, status_every_s,
    )  # fmt: skip
    records = {}
    for t in tasks:
        records[t] = json.loads((part[t] / "eval.json").read_text())["records"][t]
        shutil.rmtree(part[t])
    return records


def run_families(
    make_agent: Callable[[], Any],
    cfg,
    tokenizer: str | Path,
    checkpoint: str | Path | None,
    out: str | Path,
    workers: int = 1,
    tasks=None,
    split: str = "val_unseen",
    episodes: int = 50,
    num_scenes: int = 25,
    sample: bool = False,
    seed: int = 0,
    samples: int = 1,
) -> dict[str, list[dict[str, Any]]]:
    """The records of ``navrl eval``, in this process or one process per family.

    :func:`run_agent` here, or with ``workers > 1`` and several families
    :func:`run_parallel` (the same records). ``make_agent()`` builds the in-process agent of
    ``checkpoint`` at ``tokenizer`` (None: the random baseline), only when it runs here; the
    processes load the same files with the same ``sample`` and ``seed``. ``samples``
    rollouts per episode (records per episode and sample index). ``tasks`` None: every
    family of the registry.
    """
    tasks = family_names() if tasks is None else tasks
    if workers > 1 and len(tasks) > 1:
        spec_of = eval_spec(
            tokenizer, checkpoint, split, episodes, num_scenes, sample, seed, samples
        )
        return run_parallel(cfg, out, tasks, spec_of, workers)
    return run_agent(make_agent(), cfg, tasks, split, episodes, num_scenes, samples=samples)
