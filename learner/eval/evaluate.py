"""Evaluation runs: a policy in the simulator, one record per episode, per task family.

Episodes are seeds ``0..n-1`` of the split's scene rotation, so every policy meets the same
episodes; :mod:`learner.eval.tables` turns the records into the paper's tables. The families
and their envs come from :data:`rl_service.families.FAMILIES`; envs are made from their
Gymnasium ids (``sim_worker:navrl/VLN-v0`` ...), so the learner depends on no simulator
module.

Offers:
    ENV_IDS, run_episodes, run_agent, run_parallel (one process per family) with eval_spec,
    run_families (either).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from rl_service.families import FAMILIES, family_names, get_family
from rl_service.interfaces import EpisodeSamplingError
from rl_service.runtime.child import FunctionSpec
from rl_service.runtime.progress import report_progress

__all__ = ["ENV_IDS", "eval_spec", "run_agent", "run_episodes", "run_families", "run_parallel"]

ENV_IDS = {f.name: f.gym_entry for f in FAMILIES}  # family name -> ``gymnasium.make`` id


def run_episodes(
    task: str,
    act: Callable[[dict, dict], dict],
    begin: Callable[[dict], None],
    cfg,
    split: str = "val_unseen",
    episodes: int = 50,
    num_scenes: int = 25,
    seed_offset: int = 0,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run ``episodes`` episodes of one task; returns one record per episode.

    Args:
        task: A task family (:func:`rl_service.families.family_names`).
        act: ``act(obs, info) -> action`` for the env.
        begin: Called with the first observation of each episode (agents reset there).
        cfg: Config passed to the env.
        split: Scene split.
        episodes: Episodes (seeds ``seed_offset .. seed_offset + episodes - 1``); a seed that
            makes no valid episode in its scene is skipped (named on stderr), so fewer
            records may come back.
        num_scenes: Scenes in the rotation.
        seed_offset: First seed.
        progress: Progress line on stderr.
    """
    entry = get_family(task).gym_entry  # by id: Gymnasium imports the simulator
    env = gym.make(
        entry, split=split, num_scenes=num_scenes, config=cfg, randomize_camera=False
    ).unwrapped
    records, skipped = [], []
    report_progress(task, 0, episodes, "episodes")  # to a parent run_per_task, if any
    for k in range(episodes):
        try:
            obs, info = env.reset(seed=seed_offset + k)
        except EpisodeSamplingError as exc:  # the same seeds for every agent: comparable
            skipped.append(f"seed {seed_offset + k} ({exc})")
            report_progress(task, k + 1, episodes, "episodes", f"{len(skipped)} skipped")
            continue
        begin(obs)
        meta = {
            "scene_type": info["scene_type"],
            "episode_type": info["episode_type"],
            "scene_id": info["scene_id"],
            "seed": seed_offset + k,
        }
        while True:
            obs, _, term, trunc, info = env.step(act(obs, info))
            if term or trunc:
                break
        records.append({**meta, **info["metrics"], "reward": info["reward_terms"]["reward_total"]})
        sr = np.mean([r["success"] for r in records])
        report_progress(task, k + 1, episodes, "episodes", f"SR {sr:.3f}")
        if progress:
            print(f"\r{task} {k + 1}/{episodes} SR {sr:.3f}", end="", file=sys.stderr, flush=True)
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
) -> dict[str, list[dict[str, Any]]]:
    """:func:`run_episodes` of an agent on each task, by task.

    The agent is a :class:`~learner.eval.agent.PolicyAgent` or
    :class:`~learner.eval.agent.RandomAgent`:
    ``reset(instruction)`` at each episode start, ``act(obs) -> (action, ids)`` per decision.
    ``tasks`` None: every family of the registry.
    """
    tasks = family_names() if tasks is None else tasks
    return {
        t: run_episodes(
            t,
            lambda obs, info: agent.act(obs)[0],
            lambda obs: agent.reset(obs["instruction"]),
            cfg,
            split,
            episodes,
            num_scenes,
            progress=progress,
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
) -> dict[str, list[dict[str, Any]]]:
    """The records of ``navrl eval``, in this process or one process per family.

    :func:`run_agent` here, or with ``workers > 1`` and several families
    :func:`run_parallel` (the same records). ``make_agent()`` builds the in-process agent of
    ``checkpoint`` at ``tokenizer`` (None: the random baseline), only when it runs here; the
    processes load the same files with the same ``sample`` and ``seed``. ``tasks`` None:
    every family of the registry.
    """
    tasks = family_names() if tasks is None else tasks
    if workers > 1 and len(tasks) > 1:
        spec_of = eval_spec(tokenizer, checkpoint, split, episodes, num_scenes, sample, seed)
        return run_parallel(cfg, out, tasks, spec_of, workers)
    return run_agent(make_agent(), cfg, tasks, split, episodes, num_scenes)
