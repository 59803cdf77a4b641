"""The difficulty-binned episode pool (paper: rollout infrastructure, training-set construction).

Every candidate episode (task, scene, seed) is rolled out K times with the SFT policy
(sampling); it is binned always-solved (K successes), never-solved (0) or mixed. Iterations
draw B seeds with pairwise-distinct scenes, mixed ones dominating and a small configured
share of each extreme: :class:`PoolSampler` draws without replacement across iterations
(an entry comes back only once its bin has been used up) and saves its place in a JSON
state, so a resumed learner goes on where it stopped; :func:`sample_seeds` draws with
replacement (one batch, no memory). Building a pool from a checkpoint, resumably and one
process per task family, is :mod:`learner.eval.poolbuild`.

Offers:
    PoolEntry, PoolSampler, score_candidate, build_pool, save_pool, load_pool, sample_seeds,
    bin_counts, group_jobs.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from learner.grpo.rngstate import restore_rng, rng_state
from learner.grpo.seeds import generator
from rl_service.interfaces import EpisodeSamplingError
from rl_service.net.messages import RolloutJob

__all__ = [
    "BINS",
    "PoolEntry",
    "PoolSampler",
    "bin_counts",
    "build_pool",
    "group_jobs",
    "load_pool",
    "sample_seeds",
    "save_pool",
    "score_candidate",
]

BINS = ("always", "mixed", "never")
FORMAT = "navrl-pool-v1"
SAMPLER_FORMAT = "navrl-pool-sampler-v1"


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

    @property
    def key(self) -> str:
        """The entry's identity across restarts and quarantine lists: ``task/scene_id/seed``."""
        return f"{self.task}/{self.scene_id}/{self.seed}"


def score_candidate(run_episode, task: str, seed: int, k: int) -> PoolEntry:
    """Roll one candidate out ``k`` times and count its successes.

    Args:
        run_episode: ``run_episode(task, seed, rollout) -> (scene_id, scene_hash, success)``.
        task: Task family.
        seed: Episode seed.
        k: Rollouts.

    Raises:
        EpisodeSamplingError: The seed makes no valid episode (from ``run_episode``).
    """
    wins, scene, digest = 0, "", ""
    for r in range(k):
        scene, digest, ok = run_episode(task, seed, r)
        wins += int(ok)
    return PoolEntry(task, scene, digest, int(seed), wins, k)


def build_pool(
    run_episode, candidates: list[tuple[str, int]], k: int, progress: bool = True
) -> list[PoolEntry]:
    """Bin candidates by K rollouts each, in memory (:mod:`learner.eval.poolbuild` resumes).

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
        try:
            pool.append(score_candidate(run_episode, task, seed, k))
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
    """Write the pool as JSON, atomically (a temporary file beside it, then a rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps({"format": FORMAT, "entries": [asdict(e) for e in pool]}))
    os.replace(tmp, path)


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


class PoolSampler:
    """Draws pool entries without replacement across draws: one pass per bin at a time.

    Each bin (always / mixed / never) is walked in passes; a pass is a random order of the
    bin's entries, and the next pass (a fresh random order) starts only once every entry of
    the current one has been drawn. A draw fills its slots one at a time: a slot picks a bin
    with probability proportional to its share among the bins whose current pass still holds
    an entry of a scene this draw has not used (and not in ``exclude_scenes``), then that
    pass's next such entry. Hence no entry repeats before its bin has been used up, and the
    entries of one draw have pairwise-distinct scenes.

    In full, a slot takes the first of: (1) a fresh entry (one its bin's current pass has
    not drawn) of a free scene, from the bins with a share, by shares; (2) an entry of a free
    scene that its bin's current pass drew already, from the bins with a share, by shares,
    the entry uniformly: an early repeat, which happens only when every fresh entry of those
    bins is of a scene the draw has taken; (3) and (4): the same from the bins without a
    share, uniformly. Every repeat, early or not, counts in :attr:`revisits`.

    Call sequence (the learner)::

        sampler = PoolSampler(pool, shares, seed, exclude=quarantined)  # or from_state()
        entries = sampler.draw(B)                         # one iteration's seeds
        more = sampler.draw(m, {e.scene_id for e in entries})  # a refill of that iteration
        sampler.exclude([entry.key])                      # a seed quarantined for good
        state = sampler.state()                           # JSON, into the learner's state

    Args:
        pool: The entries (any order; a state does not depend on it).
        shares: Weight per bin name (``always`` / ``mixed`` / ``never``; missing: 0).
        seed: The run's seed (``learner.seed``): the generator of pass orders and bin
            choices is its ``sampler`` stream (:mod:`learner.grpo.seeds`), apart from the
            trainer's.
        exclude: Keys (:attr:`PoolEntry.key`) of entries never to draw (quarantined).

    Attributes:
        revisits: Draws so far of an entry that had been drawn before (cumulative, also
            across :meth:`state` / :meth:`from_state`).
        draws: Entries drawn so far (cumulative).

    Raises:
        ValueError: An unknown bin or a negative or non-finite share, an ``exclude`` key
            that is not in the pool.
    """

    def __init__(
        self,
        pool: list[PoolEntry],
        shares: dict[str, float],
        seed: int,
        exclude: Iterable[str] = (),
    ) -> None:
        bad = {b: v for b, v in shares.items() if b not in BINS or not math.isfinite(v) or v < 0}
        if bad:
            raise ValueError(f"pool shares: expected bins {BINS}, finite and >= 0; got {bad}")
        self.shares = {b: float(shares.get(b, 0.0)) for b in BINS}
        self._bins = {b: sorted((e for e in pool if e.bin == b), key=_canonical) for b in BINS}
        self._index: dict[str, list[tuple[str, int]]] = {}  # key -> (bin, index) of each
        for b in BINS:
            for i, e in enumerate(self._bins[b]):
                self._index.setdefault(e.key, []).append((b, i))
        self._rng = generator(seed, "sampler")
        self._pass = dict.fromkeys(BINS, 0)  # current pass per bin; 0: none started
        self._left: dict[str, list[int]] = {b: [] for b in BINS}  # current pass, in order
        self._excluded: set[str] = set()
        self.revisits = self.draws = 0
        self.exclude(exclude)

    @property
    def passes(self) -> dict[str, int]:
        """The pass each bin is in (1: its first; 0: not drawn from yet)."""
        return dict(self._pass)

    def exclude(self, keys: Iterable[str]) -> None:
        """Never draw these entries again (quarantined); excluding twice is harmless.

        Args:
            keys: :attr:`PoolEntry.key` of each (every entry of that key goes).

        Raises:
            ValueError: A key that is not in the pool (named).
        """
        keys = set(keys)
        unknown = sorted(keys - self._index.keys())
        if unknown:
            raise ValueError(f"pool: cannot exclude {unknown[:3]}: not in the pool")
        for key in keys - self._excluded:
            for b, i in self._index[key]:
                if i in self._left[b]:
                    self._left[b].remove(i)
        self._excluded |= keys

    def draw(self, n: int, exclude_scenes: Iterable[str] = frozenset()) -> list[PoolEntry]:
        """``n`` entries, scenes pairwise distinct and not in ``exclude_scenes``.

        Args:
            n: Entries to draw.
            exclude_scenes: Scenes not to draw (an iteration's scenes when refilling it).

        Raises:
            ValueError: Fewer drawable scenes than ``n``; says how many the pool has, how
                many ``exclude_scenes`` took and how many only quarantined entries hold.
                The sampler is left as it was.
        """
        used = set(exclude_scenes)
        live = {e.scene_id for b in BINS for e in self._bins[b] if e.key not in self._excluded}
        if n < 0 or len(live - used) < n:
            every = {e.scene_id for b in BINS for e in self._bins[b]}
            raise ValueError(
                f"pool: {len(live - used)} distinct scenes to draw from, need {n} (the pool "
                f"has {len(every)}; {len(live & used)} are in exclude_scenes, "
                f"{len(every - live)} hold only quarantined entries)"
            )
        out = []
        for _ in range(n):
            entry = self._slot(used)
            used.add(entry.scene_id)
            out.append(entry)
        self.draws += n
        return out

    def _slot(self, used: set[str]) -> PoolEntry:
        """One entry of a scene not in ``used`` (there is one: :meth:`draw` checked)."""
        fresh: dict[str, int] = {}  # bin -> position in its pass of the first free entry
        for b in BINS:
            if not self._left[b]:
                self._new_pass(b)
            entries = self._bins[b]
            pos = next(
                (j for j, i in enumerate(self._left[b]) if entries[i].scene_id not in used), None
            )
            if pos is not None:
                fresh[b] = pos
        for shared in (True, False):
            b = self._pick_bin([b for b in fresh if (self.shares[b] > 0) == shared])
            if b is not None:
                i = self._left[b].pop(fresh[b])
                self.revisits += int(self._pass[b] > 1)  # pass 1 drew each entry once
                return self._bins[b][i]
            stale = {  # drawn in this pass already, of a free scene: an early repeat
                b: self._drawn_in_pass(b, used) for b in BINS if (self.shares[b] > 0) == shared
            }
            b = self._pick_bin([b for b, idx in stale.items() if idx])
            if b is not None:
                self.revisits += 1
                return self._bins[b][stale[b][int(self._rng.integers(len(stale[b])))]]
        raise AssertionError("unreachable: draw() checked that a free scene is left")

    def _drawn_in_pass(self, b: str, used: set[str]) -> list[int]:
        """Bin ``b``'s entries drawn in its current pass whose scene is not in ``used``."""
        left = set(self._left[b])
        return [
            i
            for i, e in enumerate(self._bins[b])
            if i not in left and e.scene_id not in used and e.key not in self._excluded
        ]

    def _pick_bin(self, bins: list[str]) -> str | None:
        """A bin of ``bins`` with probability proportional to its share (uniform if all 0)."""
        if not bins:
            return None
        w = np.array([self.shares[b] for b in bins])
        w = w if w.sum() > 0 else np.ones(len(bins))
        return bins[int(self._rng.choice(len(bins), p=w / w.sum()))]

    def _new_pass(self, b: str) -> None:
        """Start bin ``b``'s next pass: its drawable entries in a fresh random order."""
        idx = [i for i, e in enumerate(self._bins[b]) if e.key not in self._excluded]
        if idx:
            self._pass[b] += 1
            self._left[b] = [idx[j] for j in self._rng.permutation(len(idx)).tolist()]

    def _fingerprint(self) -> str:
        """sha256 over the pool's keys and bins: a state belongs to this pool only."""
        text = "\n".join(f"{b}:{e.key}" for b in BINS for e in self._bins[b])
        return hashlib.sha256(text.encode()).hexdigest()

    def state(self) -> dict:
        """Everything a resumed sampler needs, JSON-serialisable (plain ints and strings).

        Holds the generator state, each bin's pass number and the rest of its current pass
        (indices into the bin's entries in a canonical order, in pass order), the excluded keys,
        the counters and a fingerprint of the pool. About 6 bytes per pool entry.
        """
        return {
            "format": SAMPLER_FORMAT,
            "pool_sha256": self._fingerprint(),
            "rng": rng_state(self._rng),  # whole: the buffered 32-bit half too
            "passes": {b: int(self._pass[b]) for b in BINS},
            "left": {b: [int(i) for i in self._left[b]] for b in BINS},
            "excluded": sorted(self._excluded),
            "draws": int(self.draws),
            "revisits": int(self.revisits),
        }

    @classmethod
    def from_state(
        cls, pool: list[PoolEntry], shares: dict[str, float], state: dict
    ) -> PoolSampler:
        """The sampler that wrote ``state`` (:meth:`state`): the same future draws.

        Args:
            pool: The pool the state was written for (any order).
            shares: Bin shares (may differ from the saved sampler's; they weigh future slots).
            state: A :meth:`state` dict, e.g. after a JSON round trip.

        Raises:
            ValueError: Not a sampler state, one of another pool, or inconsistent.
        """
        if not isinstance(state, dict) or state.get("format") != SAMPLER_FORMAT:
            got = state.get("format") if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"sampler state: expected format {SAMPLER_FORMAT!r}, got {got!r}")
        try:
            self = cls(pool, shares, 0, exclude=state["excluded"])
            if state["pool_sha256"] != self._fingerprint():
                raise ValueError("it was written for another pool (keys or bins differ)")
            restore_rng(self._rng, state["rng"], "sampler rng")
            for b in BINS:
                left, n = [int(i) for i in state["left"][b]], len(self._bins[b])
                if int(state["passes"][b]) < 0 or len(set(left)) != len(left):
                    raise ValueError(f"bin {b}: bad pass {state['passes'][b]} or repeated index")
                if any(not 0 <= i < n or self._bins[b][i].key in self._excluded for i in left):
                    raise ValueError(f"bin {b}: an index outside its {n} drawable entries")
                self._pass[b], self._left[b] = int(state["passes"][b]), left
            self.draws, self.revisits = int(state["draws"]), int(state["revisits"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"sampler state: {exc}") from exc
        return self


def _canonical(e: PoolEntry) -> tuple:
    """Sort key of entries within a bin: a sampler state indexes this order."""
    return (e.key, e.scene_hash, e.successes, e.rollouts)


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
        entries: The iteration's seeds (:meth:`PoolSampler.draw`).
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
