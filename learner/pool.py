"""The difficulty-binned episode pool (paper: rollout infrastructure, training-set construction).

Every candidate episode (task, scene, seed) is rolled out K times with the SFT policy
(sampling); it is binned always-solved (K successes), never-solved (0) or mixed. Iterations
draw B seeds with pairwise-distinct scenes, mixed ones dominating and a small configured
share of each extreme.

Offers:
    PoolEntry, build_pool, save_pool, load_pool, sample_seeds, bin_counts, group_jobs.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from rl_service.interfaces import EpisodeSamplingError
from rl_service.messages import RolloutJob

__all__ = [
    "BINS",
    "PoolEntry",
    "bin_counts",
    "build_pool",
    "group_jobs",
    "load_pool",
    "sample_seeds",
    "save_pool",
]

BINS = ("always", "mixed", "never")
FORMAT = "navrl-pool-v1"


@dataclass(frozen=True)
class PoolEntry:
    """One candidate episode and how the SFT policy did on it."""

    task: str
    scene_id: str
    scene_hash: str
    seed: int
    successes: int
    rollouts: int

    @property
    def bin(self) -> str:
        """The bin: always, mixed or never (solved)."""
        if self.successes == self.rollouts:
            return "always"
        return "never" if self.successes == 0 else "mixed"


def build_pool(
    run_episode, candidates: list[tuple[str, int]], k: int, progress: bool = True
) -> list[PoolEntry]:
    """Bin candidates by K rollouts each.

    Args:
        run_episode: ``run_episode(task, seed, rollout) -> (scene_id, scene_hash, success)``.
        candidates: ``(task, seed)`` pairs.
        k: Rollouts per candidate.
        progress: Progress line on stderr.

    A candidate whose seed makes no valid episode (``EpisodeSamplingError``, e.g. no route
    of the required length in that scene) is left out and named on stderr; the rest of the
    build goes on.
    """
    pool, skipped = [], []
    for n, (task, seed) in enumerate(candidates):
        wins, scene, digest = 0, "", ""
        try:
            for r in range(k):
                scene, digest, ok = run_episode(task, seed, r)
                wins += int(ok)
            pool.append(PoolEntry(task, scene, digest, int(seed), wins, k))
        except EpisodeSamplingError as exc:  # the seed makes no valid episode: not a candidate
            skipped.append(f"{task} seed {seed}: {exc}")
        if progress:
            counts = {**bin_counts(pool), "unsampleable": len(skipped)}
            print(f"\rpool {n + 1}/{len(candidates)} {counts}", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
        for line in skipped:
            print(f"pool: skipped {line}", file=sys.stderr)
    return pool


def bin_counts(pool: list[PoolEntry]) -> dict[str, int]:
    """Entries per bin."""
    return {b: sum(e.bin == b for e in pool) for b in BINS}


def save_pool(pool: list[PoolEntry], path: str | Path) -> None:
    """Write the pool as JSON."""
    Path(path).write_text(json.dumps({"format": FORMAT, "entries": [asdict(e) for e in pool]}))


def load_pool(path: str | Path) -> list[PoolEntry]:
    """Read a pool written by :func:`save_pool`; errors name the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pool file not found: {path}")
    try:
        data = json.loads(path.read_text())
        if data.get("format") != FORMAT:
            raise ValueError(f"expected format {FORMAT!r}, got {data.get('format')!r}")
        return [PoolEntry(**e) for e in data["entries"]]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not a navrl pool ({exc})") from exc


def sample_seeds(
    pool: list[PoolEntry], batch: int, shares: dict[str, float], rng: np.random.Generator
) -> list[PoolEntry]:
    """Draw ``batch`` entries with pairwise-distinct scenes, bins mixed by ``shares``.

    Each slot picks a bin with probability proportional to its share (bins that are empty,
    or whose scenes are all taken, drop out), then an entry of an unused scene uniformly.

    Raises:
        ValueError: Fewer distinct scenes in the pool than ``batch``.
    """
    if len({e.scene_id for e in pool}) < batch:
        raise ValueError(f"pool: {len({e.scene_id for e in pool})} distinct scenes, need {batch}")
    by_bin = {b: [e for e in pool if e.bin == b] for b in BINS}
    used: set[str] = set()
    out: list[PoolEntry] = []
    while len(out) < batch:
        avail = {b: [e for e in by_bin[b] if e.scene_id not in used] for b in BINS}
        weights = np.array([shares.get(b, 0.0) if avail[b] else 0.0 for b in BINS])
        if weights.sum() == 0:  # only bins with a zero share are left
            weights = np.array([1.0 if avail[b] else 0.0 for b in BINS])
        b = BINS[int(rng.choice(3, p=weights / weights.sum()))]
        entry = avail[b][int(rng.integers(len(avail[b])))]
        used.add(entry.scene_id)
        out.append(entry)
    return out


def group_jobs(
    entries: list[PoolEntry],
    iteration: int,
    cfg,
    version: int,
    codebook: str,
    tag: str = "it",
) -> list[RolloutJob]:
    """One sampling job of all G rollouts per drawn entry (``learner.grpo.group_size``).

    Args:
        entries: The iteration's seeds (:func:`sample_seeds`).
        iteration: Learner iteration the jobs belong to.
        cfg: The run's config (G, ``inference.prefix_len``).
        version: The policy version the learner expects to be served.
        codebook: The served policy's RVQ codebook hash (workers refuse another tokenizer).
        tag: Job id prefix: ``<tag><iteration>-<k>-<seed>``.
    """
    g = cfg.learner.grpo.group_size
    return [
        RolloutJob(
            job_id=f"{tag}{iteration}-{k}-{e.seed}",
            iteration=iteration,
            seed=e.seed,
            task=e.task,
            scene_id=e.scene_id,
            scene_hash=e.scene_hash,
            group_size=g,
            group_indices=tuple(range(g)),
            policy_version=version,
            prefix_len=cfg.inference.prefix_len,
            sample=True,
            codebook_hash=codebook,
        )
        for k, e in enumerate(entries)
    ]
