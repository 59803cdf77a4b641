"""``navrl pool``: K sampled rollouts per candidate with the SFT checkpoint, resumable.

Candidates are train-split episodes spread over the task families of
:data:`rl_service.families.FAMILIES` (seeds ``1_000_000 + 0..n-1`` per family, apart from the
SFT data's); envs are made by their Gymnasium ids. Each rollout's sampler is seeded by
(family, seed, rollout), so a candidate's result depends neither on the order, the process
nor a resume.

Each family's results go to its part file ``<out stem>.<family>.part.jsonl`` beside
``out``: a header line (what the candidates are: family, first seed, count, K, the
checkpoint's weights sha256, the sampling temperature, the train scenes), then one JSON line
per candidate, appended and flushed as it finishes (its pool entry, or why its seed makes no
episode). A rerun of the same command skips the candidates already there and goes on; a
torn last line (a kill mid-write) is dropped and that candidate redone. A rerun whose
candidates or K (or checkpoint, temperature, train scenes) differ from what a part file
recorded is a ``ValueError`` that names the key, both values and the part file (rerun with
the recorded values, or delete the part to start that family over). Once every family is
complete the pool file is written atomically (tmp + rename), the part files are removed, and
the summary goes to ``<out stem>.report.json`` beside it: bin counts and shares overall and
per family, each family's histogram of successes out of K, and the mixed share the same
candidates would have shown with fewer rollouts (:func:`bin_report`), the measure that
picks K and the pool's mixed share. K defaults to ``learner.pool.rollouts_per_candidate``;
below :data:`MIN_K` the build warns.

``workers > 1`` fills each unfinished family's part in its own
:func:`learner.entrypoints.pool_part` process
(:func:`rl_service.runtime.parallel.run_per_task`)
and shows each family's progress (count, rate, ETA, bins so far) as the processes report it
(:func:`rl_service.runtime.progress.report_progress`).

Offers:
    build_from_checkpoint, bin_report, mixed_chance, fill_part, join_parts, part_header,
    part_path, read_part, report_path; MIN_K.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import sys
import time
import zlib
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path

import numpy as np

from learner.grpo.pool import PoolEntry, bin_counts, save_pool, score_candidate
from rl_service.families import family_names, get_family
from rl_service.interfaces import EpisodeSamplingError
from rl_service.runtime.progress import report_progress

__all__ = [
    "MIN_K",
    "bin_report",
    "build_from_checkpoint",
    "fill_part",
    "join_parts",
    "part_header",
    "mixed_chance",
    "part_path",
    "read_part",
    "report_path",
]

PART_FORMAT = "navrl-pool-part-v1"
FIRST_SEED = 1_000_000  # candidate seeds start here: apart from the SFT data's seeds
MIN_K = 4  # count: fewer rollouts per candidate miss most mixed ones (a warning names them)
STATUS_EVERY_S = 5.0  # s: the parent's progress lines, per family, at most this often
# What a part header's keys are, for errors that say how to rerun.
HEADER_KEYS = {
    "task": "task family",
    "first_seed": "first candidate seed",
    "candidates": "candidates per family (--candidates is split over the families)",
    "k": "rollouts per candidate (--k)",
    "policy": "the checkpoint's weights sha256",
    "temperature": "inference.temperature",
    "train_scenes": "learner.sft.train_scenes",
}

# A candidate's result in a part file: its pool entry, or why its seed makes no episode.
Result = PoolEntry | str


def part_path(out: str | Path, task: str) -> Path:
    """The part file of ``task`` for the pool file ``out``: ``<stem>.<task>.part.jsonl``."""
    out = Path(out)
    return out.with_name(f"{out.stem}.{task}.part.jsonl")


def part_header(task: str, candidates: int, k: int, **meta) -> dict:
    """A part file's first line: what its candidates are.

    Args:
        task: Task family.
        candidates: Candidates of this family (seeds ``FIRST_SEED + 0..candidates-1``).
        k: Rollouts per candidate.
        **meta: Anything else results depend on (JSON values), checked on resume.
    """
    return {
        "format": PART_FORMAT,
        "task": task,
        "first_seed": FIRST_SEED,
        "candidates": int(candidates),
        "k": int(k),
        **meta,
    }


def _seeds(header: dict) -> range:
    return range(header["first_seed"], header["first_seed"] + header["candidates"])


def _parse_result(line: bytes, header: dict) -> tuple[int, Result]:
    """One result line; ``ValueError`` if it is not one of ``header``'s candidates."""
    rec = json.loads(line)
    seed = rec["seed"]
    if not isinstance(seed, int) or seed not in _seeds(header):
        raise ValueError(f"seed {seed!r} is not one of the candidates")
    if "unsampleable" in rec:
        return seed, str(rec["unsampleable"])
    entry = PoolEntry(**rec)
    k = header["k"]
    if entry.task != header["task"] or entry.rollouts != k or not 0 <= entry.successes <= k:
        raise ValueError(f"entry {rec} does not fit task {header['task']!r}, k={k}")
    return seed, entry


def _read(raw: bytes, path: Path, header: dict) -> tuple[dict[int, Result], int]:
    """The results in a part file's bytes and the length of its good prefix.

    A torn or unreadable last line is left out of both (its candidate is redone); a file
    without a complete header line counts as empty.

    Raises:
        ValueError: A header of other candidates (names the key, both values and the
            file), or an unreadable line before the last one.
    """
    lines = raw.split(b"\n")
    complete = lines[:-1]  # lines[-1]: b"" or a line torn before its newline
    if not complete:
        return {}, 0
    try:
        got = json.loads(complete[0])
        if not isinstance(got, dict) or got.get("format") != PART_FORMAT:
            raise ValueError(f"expected format {PART_FORMAT!r}")
    except ValueError as exc:
        if len(complete) == 1:  # a header torn by a kill: start over
            return {}, 0
        raise ValueError(f"{path}: not a pool part file ({exc}); delete it to start over") from exc
    for key in sorted(got.keys() | header.keys()):
        if got.get(key) != header.get(key):
            raise ValueError(
                f"{path}: recorded {HEADER_KEYS.get(key, key)} = {got.get(key)!r}, this run "
                f"asks {header.get(key)!r}; rerun with the recorded value, or delete the "
                "part file to score this family's candidates again"
            )
    results: dict[int, Result] = {}
    good = len(complete[0]) + 1
    for n, line in enumerate(complete[1:], start=2):
        try:
            seed, result = _parse_result(line, header)
            if seed in results:
                raise ValueError(f"seed {seed} twice")
        except (ValueError, KeyError, TypeError) as exc:
            if n == len(complete):  # the last line: written when the machine went down
                break
            raise ValueError(f"{path}: line {n} is not a candidate's result ({exc})") from exc
        results[seed] = result
        good += len(line) + 1
    return results, good


def read_part(path: str | Path, header: dict) -> dict[int, Result]:
    """The results recorded in a part file (empty when there is none): seed -> result.

    Args:
        path: The part file.
        header: What this run's candidates are (:func:`part_header`).

    Raises:
        ValueError: The file records other candidates (the key and both values named), or
            holds an unreadable line before its last.
    """
    path = Path(path)
    return _read(path.read_bytes(), path, header)[0] if path.is_file() else {}


def fill_part(
    run_episode,
    header: dict,
    path: str | Path,
    progress: bool = True,
) -> dict[int, Result]:
    """Score the candidates of ``header`` that ``path`` does not hold yet; returns them all.

    Each result is appended to ``path`` as one JSON line, flushed and synced, as soon as its
    candidate finishes, so an interrupted fill loses at most the candidate it was on. The
    file is locked while filling (a second build of the same part is refused).

    Args:
        run_episode: ``run_episode(task, seed, rollout) -> (scene_id, scene_hash, success)``;
            raises ``EpisodeSamplingError`` for a seed that makes no episode (recorded as
            such, not retried).
        header: The candidates (:func:`part_header`).
        path: The family's part file (created if missing).
        progress: A progress line on stderr (updated in place): count, bins, rate, ETA.

    Raises:
        ValueError: ``path`` records other candidates, is corrupt before its last line, or
            another process is filling it.
    """
    path, task, k = Path(path), header["task"], header["k"]
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+b") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(f"{path}: another navrl pool is filling this part file") from None
        f.seek(0)
        results, good = _read(f.read(), path, header)
        f.truncate(good)  # a torn last line goes; appends start on a line of their own
        if good == 0:
            _append(f, header)
        todo = [s for s in _seeds(header) if s not in results]
        if progress and results:
            print(f"pool {task}: {len(results)} candidates already in {path}", file=sys.stderr)
        t0 = time.monotonic()
        report_progress(task, len(results), header["candidates"], "candidates")
        for n, seed in enumerate(todo):
            try:
                entry = score_candidate(run_episode, task, seed, k)
                results[seed] = entry
                _append(f, asdict(entry))
            except EpisodeSamplingError as exc:  # the seed makes no valid episode
                results[seed] = str(exc)
                _append(f, {"seed": seed, "unsampleable": str(exc)})
            report_progress(task, len(results), header["candidates"], "candidates", _bins(results))
            if progress:
                line = _progress_line(task, results, header, n + 1, len(todo), t0)
                print(f"\r{line}", end="", file=sys.stderr, flush=True)
        if progress and todo:
            print(file=sys.stderr)
    return results


def _append(f, record: dict) -> None:
    """One JSON line, on disk before this returns."""
    f.write(json.dumps(record).encode() + b"\n")
    f.flush()
    os.fsync(f.fileno())


def _progress_line(task: str, results: dict, header: dict, done: int, todo: int, t0: float):
    """``pool <task>: n/N candidates, bins ..., rate/min, ETA``; the rate is this run's."""
    per_s = done / max(time.monotonic() - t0, 1e-9)
    eta = _duration((todo - done) / per_s)
    return (
        f"pool {task}: {len(results)}/{header['candidates']} candidates, {_bins(results)}, "
        f"{60 * per_s:.1f}/min, ETA {eta}"
    )


def _bins(results: dict) -> str:
    """``mixed 3 always 1 never 0, unsampleable 1``: the results so far."""
    entries = [r for r in results.values() if isinstance(r, PoolEntry)]
    bins = " ".join(f"{b} {n}" for b, n in bin_counts(entries).items())
    return f"{bins}, unsampleable {len(results) - len(entries)}"


def _duration(seconds: float) -> str:
    """``1h02m``, ``4m05s`` or ``12s``."""
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    return f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"


def join_parts(
    out: str | Path, headers: dict[str, dict], progress: bool = True
) -> tuple[list[PoolEntry], list[str]]:
    """Write the pool of the complete part files to ``out`` (atomically), then remove them.

    Args:
        out: The pool file.
        headers: Family -> its candidates (:func:`part_header`), in pool order.
        progress: Name the unsampleable seeds on stderr (the first ten).

    Returns:
        The pool (families in ``headers`` order, each in seed order) and one line per
        candidate whose seed made no episode.

    Raises:
        ValueError: A part file records other candidates, or is not complete (nothing is
            written or removed then).
    """
    pool, skipped = [], []
    for task, header in headers.items():
        path = part_path(out, task)
        results = read_part(path, header)
        missing = [s for s in _seeds(header) if s not in results]
        if missing:
            raise ValueError(
                f"{path}: {len(missing)} of {header['candidates']} candidates not scored yet "
                f"(first: seed {missing[0]}); rerun the command to finish them"
            )
        for seed in _seeds(header):
            r = results[seed]
            if isinstance(r, PoolEntry):
                pool.append(r)
            else:
                skipped.append(f"{task} seed {seed}: {r}")
    save_pool(pool, out)
    for task in headers:
        part_path(out, task).unlink()
    if progress:
        for line in skipped[:10]:
            print(f"pool: skipped {line}", file=sys.stderr)
        if len(skipped) > 10:
            more = len(skipped) - 10
            print(f"pool: ... and {more} more seeds without an episode", file=sys.stderr)
    return pool, skipped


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
