"""``navrl pool``: K sampled rollouts per candidate with the SFT checkpoint, resumable.

Candidates are train-split episodes spread over the task families of
:data:`rl_service.families.FAMILIES` (seeds ``1_000_000 + 0..n-1`` per family, apart from the
SFT data's); envs are made by their Gymnasium ids. Each rollout's sampler is seeded by
(family, seed, rollout), so a candidate's result depends neither on the order, the process
nor a resume.

Each family's results go to its part file beside ``out``, a line per candidate as it
finishes (:mod:`learner.eval.poolparts`: the format, the resume after a kill, the checks that
a rerun asks for the same candidates). Once every family is complete the pool file is written
atomically, the part files are removed, and the summary goes to ``<out stem>.report.json``
beside it: bin counts and shares overall and per family, each family's histogram of
successes out of K, and the mixed share the same candidates would have shown with fewer
rollouts (:func:`bin_report`), the measure that picks K and the pool's mixed share. K
defaults to ``learner.pool.rollouts_per_candidate``; below :data:`MIN_K` the build warns.

``workers > 1`` fills each unfinished family's part in its own
:func:`learner.entrypoints.pool_part` process
(:func:`rl_service.runtime.parallel.run_per_task`)
and shows each family's progress (count, rate, ETA, bins so far) as the processes report it
(:func:`rl_service.runtime.progress.report_progress`).

Offers:
    build_from_checkpoint, bin_report, mixed_chance, report_path; MIN_K. The part files are
    :mod:`.poolparts`.
"""

from __future__ import annotations

import json
import math
import sys
import zlib
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from learner.eval.poolparts import fill_part, join_parts, part_header, part_path, read_part
from learner.grpo.pool import PoolEntry, bin_counts
from rl_service.families import family_names, get_family

__all__ = ["MIN_K", "bin_report", "build_from_checkpoint", "mixed_chance", "report_path"]

MIN_K = 4  # count: fewer rollouts per candidate miss most mixed ones (a warning names them)
STATUS_EVERY_S = 5.0  # s: the parent's progress lines, per family, at most this often


def build_from_checkpoint(
    cfg,
    checkpoint,
    tokenizer,
    out,
    candidates: int | None = None,
    k: int | None = None,
    tasks: Iterable[str] | None = None,
    workers: int = 1,
    part_only: bool = False,
    progress: bool = True,
) -> dict:
    """Build (or finish building) and save the pool; returns a summary.

    Args:
        cfg: The resolved config (episode budget, pool defaults, train scenes, temperature).
        checkpoint: The SFT policy that scores the candidates (sampling).
        tokenizer: Its RVQ tokenizer file.
        out: The pool file to write (JSON); the part files go beside it.
        candidates: Candidates over all ``tasks`` (``n // len(tasks)`` each); default the
            config's ``learner.pool.candidates``.
        k: Rollouts per candidate; default ``learner.pool.rollouts_per_candidate``.
        tasks: Task families to draw candidates from, in this order; default every family
            of the registry.
        workers: Processes at once, one task family each.
        part_only: Fill the families' part files and stop (what the per-family processes
            of ``workers > 1`` do); the pool file is not written.
        progress: Progress lines on stderr.

    Returns:
        ``{"pool", "entries", "bins", "k", "unsampleable", "resumed", "shares",
        "mixed_share", "families"}``: the pool file, its entry count and bin counts, K,
        seeds without an episode, candidates found already scored in part files, and
        :func:`bin_report` (bin shares, per family the successes histogram and the mixed
        share at smaller K). Also written to :func:`report_path`. With ``part_only`` the
        same over the parts (``pool``: None; no report file).

    Raises:
        ValueError: An unknown task family; a part file of other candidates or K.
        WorkerFailed: A worker process failed (named, with the tail of its stderr).
    """
    known = family_names()
    tasks = known if tasks is None else tuple(tasks)
    unknown = [t for t in tasks if t not in known]
    if unknown:
        raise ValueError(f"pool: unknown task families {unknown}; expected some of {known}")
    n = candidates if candidates is not None else cfg.learner.pool.candidates
    k = k if k is not None else cfg.learner.pool.rollouts_per_candidate
    if k < MIN_K and progress:
        print(
            f"pool: warning: K = {k} rollouts per candidate; with fewer than {MIN_K} most "
            "candidates the policy solves now and then land in 'never' (see the report's "
            "mixed_share_at_k)",
            file=sys.stderr,
        )
    per_task, out = max(1, n // len(tasks)), Path(out)
    meta = {
        "policy": _weights_sha256(checkpoint),
        "temperature": float(cfg.inference.temperature),
        "train_scenes": int(cfg.learner.sft.train_scenes),
    }
    headers = {t: part_header(t, per_task, k, **meta) for t in tasks}
    done = {t: read_part(part_path(out, t), h) for t, h in headers.items()}  # checks headers
    resumed = sum(len(r) for r in done.values())
    todo = [t for t in tasks if len(done[t]) < per_task]
    if todo and workers > 1 and len(todo) > 1 and not part_only:
        _fill_parallel(cfg, checkpoint, tokenizer, out, per_task, k, todo, workers, progress)
    elif todo:
        done.update(_fill_here(cfg, checkpoint, tokenizer, out, headers, todo, progress))
    if part_only:
        entries = [r for t in tasks for r in done[t].values() if isinstance(r, PoolEntry)]
        skipped = sum(len(done[t]) for t in tasks) - len(entries)
        return _summary(None, entries, skipped, k, resumed)
    pool, skipped = join_parts(out, headers, progress)
    summary = _summary(out, pool, len(skipped), k, resumed)
    report_path(out).write_text(json.dumps(summary, indent=2))
    return summary


def report_path(out: str | Path) -> Path:
    """The pool's report beside it: ``<stem>.report.json`` (the summary ``navrl pool`` prints)."""
    out = Path(out)
    return out.with_name(f"{out.stem}.report.json")


def _summary(out, pool, skipped: int, k: int, resumed: int) -> dict:
    return {
        "pool": None if out is None else str(out),
        "entries": len(pool),
        "bins": bin_counts(pool),
        "k": k,
        "unsampleable": skipped,
        "resumed": resumed,
        **bin_report(pool, k),
    }


def mixed_chance(successes: int, k: int, k_sub: int) -> float:
    """P(mixed) of a candidate with ``successes`` of ``k`` rollouts, had it had ``k_sub``.

    ``k_sub`` of its ``k`` rollouts drawn without replacement are mixed unless all succeed
    or all fail: ``1 - [C(s, k') + C(k - s, k')] / C(k, k')`` (hypergeometric).
    """
    if not 1 <= k_sub <= k or not 0 <= successes <= k:
        raise ValueError(f"expected 1 <= k_sub <= k and 0 <= successes <= k, got {successes}, "
                         f"{k}, {k_sub}")  # fmt: skip
    total = math.comb(k, k_sub)
    return 1.0 - (math.comb(successes, k_sub) + math.comb(k - successes, k_sub)) / total


def bin_report(pool: list[PoolEntry], k: int) -> dict:
    """What the bins say, overall and per family: the measure that picks the mixed share.

    Returns:
        ``{"shares": {bin: share of entries}, "mixed_share": share of mixed entries,
        "families": {family: {"entries", "bins", "shares", "mixed_share", "successes",
        "mixed_share_at_k"}}}``. ``successes[j]`` counts the entries with ``j`` of ``k``
        successes; ``mixed_share_at_k[k']`` is the mixed share the same candidates would
        have shown with ``k'`` rollouts each (:func:`mixed_chance`, averaged), for
        ``k' = 2..k``: how much of the mixed bin a smaller K would have missed.
    """

    def shares(entries: list[PoolEntry]) -> dict[str, float]:
        counts = bin_counts(entries)
        return {b: n / len(entries) if entries else float("nan") for b, n in counts.items()}

    families: dict[str, dict] = {}
    for task in dict.fromkeys(e.task for e in pool):
        entries = [e for e in pool if e.task == task]
        hist = [sum(e.successes == j for e in entries) for j in range(k + 1)]
        at_k = {
            str(kk): sum(n * mixed_chance(j, k, kk) for j, n in enumerate(hist)) / len(entries)
            for kk in range(2, k + 1)
        }
        own = shares(entries)
        families[task] = {
            "entries": len(entries),
            "bins": bin_counts(entries),
            "shares": own,
            "mixed_share": own["mixed"],
            "successes": hist,
            "mixed_share_at_k": at_k,
        }
    every = shares(pool)
    return {"shares": every, "mixed_share": every["mixed"], "families": families}


def _weights_sha256(checkpoint) -> str:
    """The weights sha256 its sidecar records (the loader checks the weights against it).

    A Hugging Face folder: the sha256 of its sidecar's file table
    (:func:`rl_service.policy.store.checkpoint_digest`). Empty when the sidecar cannot be
    read: loading the checkpoint then fails with the error that names it.
    """
    from rl_service.policy.meta import checkpoint_digest

    return checkpoint_digest(checkpoint)


def _rollout_seed(task: str, seed: int, rollout: int) -> int:
    """The policy sampler's seed of one rollout: a function of (family, seed, rollout) only."""
    ss = np.random.SeedSequence([zlib.crc32(task.encode()), seed, rollout])
    return int(ss.generate_state(1, np.uint64)[0])


def _fill_here(cfg, checkpoint, tokenizer, out: Path, headers, todo, progress) -> dict:
    """Fill the part files of the families ``todo`` in this process, one after another."""
    import gymnasium as gym

    from learner.eval.agent import PolicyAgent
    from rl_service.policy import load_any
    from rl_service.tokens.rvq import RVQTokenizer

    policy, tok = load_any(checkpoint, cfg), RVQTokenizer.load(tokenizer)
    scenes = cfg.learner.sft.train_scenes
    envs = {
        t: gym.make(get_family(t).gym_entry, split="train", num_scenes=scenes, config=cfg).unwrapped
        for t in todo
    }
    temp = cfg.inference.temperature  # bins are about the policy the fleet samples
    agent = PolicyAgent(policy, tok, False, temperature=temp)

    def run_episode(task: str, seed: int, r: int):
        env = envs[task]
        agent.gen.manual_seed(_rollout_seed(task, seed, r))
        obs, info = env.reset(seed=seed)
        agent.reset(obs["instruction"])
        digest, scene = info["scene_hash"], info["scene_id"]
        while True:
            obs, _, term, trunc, info = env.step(agent.act(obs)[0])
            if term or trunc:
                return scene, digest, bool(info["metrics"]["success"])

    try:
        return {t: fill_part(run_episode, headers[t], part_path(out, t), progress) for t in todo}
    finally:
        for env in envs.values():
            env.close()


def _fill_parallel(cfg, checkpoint, tokenizer, out: Path, per_task, k, todo, workers, progress):
    """Fill the families' parts in :func:`learner.entrypoints.pool_part` processes."""
    from rl_service.runtime.child import FunctionSpec
    from rl_service.runtime.parallel import run_per_task

    def spec_of(task: str, config: Path) -> FunctionSpec:
        kwargs = {"config": str(config), "checkpoint": str(checkpoint), "out": str(out)}
        kwargs |= {"tokenizer": str(tokenizer), "task": task, "candidates": per_task, "k": k}
        return FunctionSpec("learner.entrypoints.pool_part", kwargs)

    status = STATUS_EVERY_S if progress else None
    run_per_task(cfg, out.parent, todo, spec_of, workers, "pool", progress, status_every_s=status)
