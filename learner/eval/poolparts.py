"""The resumable part files of ``navrl pool``: one per task family, a line per candidate.

A family's results go to its part file ``<out stem>.<family>.part.jsonl`` beside the pool
file ``out`` (:func:`part_path`): a header line (:func:`part_header`: what the candidates
are: family, first seed, count, K, the checkpoint's weights sha256, the sampling
temperature, the train scenes), then one JSON line per candidate, appended and flushed as it
finishes (its pool entry, or why its seed makes no episode; :func:`fill_part`). A rerun of
the same command skips the candidates already there and goes on; a torn last line (a kill
mid-write) is dropped and that candidate redone. A rerun whose candidates or K (or
checkpoint, temperature, train scenes) differ from what a part file recorded is a
``ValueError`` that names the key, both values and the part file (rerun with the recorded
values, or delete the part to start that family over). Once every family is complete,
:func:`join_parts` writes the pool file atomically (tmp + rename) and removes the part
files. The build around them is :mod:`learner.eval.poolbuild`.

Offers:
    part_path, part_header, read_part, fill_part, join_parts; FIRST_SEED, PART_FORMAT.
"""

from __future__ import annotations

import fcntl
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

from learner.grpo.pool import PoolEntry, bin_counts, save_pool, score_candidate
from rl_service.interfaces import EpisodeSamplingError
from rl_service.runtime.progress import report_progress

__all__ = [
    "FIRST_SEED",
    "PART_FORMAT",
    "fill_part",
    "join_parts",
    "part_header",
    "part_path",
    "read_part",
]

PART_FORMAT = "navrl-pool-part-v1"
FIRST_SEED = 1_000_000  # candidate seeds start here: apart from the SFT data's seeds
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
