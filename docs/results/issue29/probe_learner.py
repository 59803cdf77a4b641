"""``navrl learner`` with a memory probe in its own process (issue 29: the learner's RSS).

Usage (as the learner's argv, in place of ``python -m rl_service.app.cli``)::

    python probe_learner.py OUT.jsonl [--every S] [--snap-every S] [--trace-from IT]
        [--trim-every S] [--collect-every S] -- learner --run-dir ... (the ``navrl`` arguments)

A daemon thread writes one JSON line every ``--every`` seconds: the iterations written so
far (lines of ``metrics.jsonl``), ``/proc/self/status`` (VmRSS, RssAnon, RssFile, VmData),
glibc's ``mallinfo2`` (``arena``: bytes of the sbrk/arena heaps, ``hblkhd``: mmap'd
chunks, ``uordblks``: bytes in use in the heaps, ``fordblks``: free bytes in them,
``keepcost``), ``sys.getallocatedblocks()`` (pymalloc blocks), the gc's object count and,
once tracing, tracemalloc's traced bytes and its own overhead. Every ``--snap-every``
seconds it also writes a ``"snap"`` line: the top growers since the first snapshot by
traceback (tracemalloc ``compare_to``) and by type (the gc's objects). Tracing starts at
iteration ``--trace-from`` (after the warm-up; it then sees only what is allocated later,
which is what a leak is). On SIGINT the learner stops as usual; the probe's last line
holds RSS before and after ``malloc_trim(0)``; ``--trim-every`` trims every S seconds too
(``rss_after_trim_kb`` beside that sample's VmRSS), and ``--collect-every`` runs a full
``gc.collect()`` every S seconds (``forced_collected`` and the figures after it,
``after_collect``). Every sample has the gc's collections and objects collected so far per
generation (``gc_runs``, ``gc_collected``) and its counters (``gc_count``). ``--saveall
FROM ITS`` keeps every piece of cyclic garbage (``gc.DEBUG_SAVEALL``) from iteration FROM
for ITS iterations and writes what it was (``garbage``: types, native bytes held, what
each top type refers to among the garbage).
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import sys
import threading
import time
import tracemalloc
from collections import Counter
from pathlib import Path


class _Mallinfo2(ctypes.Structure):
    _fields_ = [
        (n, ctypes.c_size_t)
        for n in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
            "uordblks", "fordblks", "keepcost",
        )
    ]  # fmt: skip


_libc = ctypes.CDLL("libc.so.6")
_libc.mallinfo2.restype = _Mallinfo2
_libc.malloc_trim.argtypes = [ctypes.c_size_t]


def mallinfo() -> dict[str, int]:
    """The heap figures of glibc's ``mallinfo2`` (all arenas), bytes."""
    m = _libc.mallinfo2()
    return {
        f"m_{k}": int(getattr(m, k))
        for k in ("arena", "hblkhd", "uordblks", "fordblks", "keepcost", "ordblks", "hblks")
    }


def proc_status() -> dict[str, int]:
    """VmRSS, RssAnon, RssFile, RssShmem, VmData, Threads from /proc/self/status (kB)."""
    keep = ("VmRSS", "RssAnon", "RssFile", "RssShmem", "VmData", "Threads")
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        k, _, v = line.partition(":")
        if k in keep:
            out[k] = int(v.split()[0])
    return out


class Lines:
    """Counts the complete lines of a growing file, reading only what was appended."""

    def __init__(self, path: Path) -> None:
        self.path, self.pos, self.n = path, 0, 0

    def count(self) -> int:
        """Complete lines so far."""
        if not self.path.is_file():
            return 0
        with self.path.open("rb") as f:
            f.seek(self.pos)
            chunk = f.read()
        end = chunk.rfind(b"\n")
        if end >= 0:
            self.n += chunk.count(b"\n", 0, end + 1)
            self.pos += end + 1
        return self.n


def garbage_summary(garbage: list, iterations: int) -> dict:
    """What the cyclic garbage of ``iterations`` iterations was: types, native bytes, a cycle."""
    import numpy as np
    import torch

    types = Counter(type(o).__qualname__ for o in garbage)
    nbytes = Counter()
    for o in garbage:
        if isinstance(o, np.ndarray) and o.flags.owndata:
            nbytes["ndarray"] += o.nbytes
        elif isinstance(o, torch.Tensor):
            nbytes["tensor"] += o.untyped_storage().nbytes()
        elif isinstance(o, bytes | bytearray):
            nbytes[type(o).__name__] += len(o)
    ids = {id(o) for o in garbage}
    samples = {}  # per type among the top: the types of the garbage it refers to
    for name, _ in types.most_common(12):
        o = next(o for o in garbage if type(o).__qualname__ == name)
        samples[name] = sorted({type(r).__qualname__ for r in gc.get_referents(o) if id(r) in ids})
    return {"iterations": iterations, "objects": len(garbage), "types": types.most_common(25),
            "native_bytes": dict(nbytes), "refers_to": samples}  # fmt: skip


def probe(
    out: Path,
    run: Path,
    every: float,
    snap_every: float,
    trace_from: int,
    trim_every: float,
    collect_every: float,
    saveall: tuple[int, int],
) -> None:
    """The sampling thread: one line to ``out`` every ``every`` seconds (module docstring)."""
    lines = Lines(run / "metrics.jsonl")
    t0 = time.time()
    base_snap = base_types = None
    state: dict = {}
    next_snap, next_trim, next_collect = 0.0, trim_every, collect_every
    with out.open("a") as f:
        while True:
            it = lines.count()
            row = {"t": round(time.time() - t0, 2), "it": it, **proc_status(), **mallinfo()}
            row["py_blocks"] = sys.getallocatedblocks()
            row["gc_objects"] = len(gc.get_objects())
            stats = gc.get_stats()
            row["gc_runs"] = [s["collections"] for s in stats]  # per generation, so far
            row["gc_collected"] = [s["collected"] for s in stats]
            row["gc_count"] = list(gc.get_count())
            if not tracemalloc.is_tracing() and it >= trace_from:
                tracemalloc.start(6)
                row["trace_started"] = True
            if tracemalloc.is_tracing():
                row["traced"], row["traced_peak"] = tracemalloc.get_traced_memory()
                row["tracemalloc_overhead"] = tracemalloc.get_tracemalloc_memory()
            now = time.time() - t0
            if trim_every > 0 and now >= next_trim:  # free heap pages back to the kernel
                next_trim = now + trim_every
                _libc.malloc_trim(0)
                row["rss_after_trim_kb"] = proc_status()["VmRSS"]
            if collect_every > 0 and now >= next_collect:  # a full collection, before / after
                next_collect = now + collect_every
                row["forced_collected"] = gc.collect()
                row["after_collect"] = {
                    "py_blocks": sys.getallocatedblocks(),
                    "gc_objects": len(gc.get_objects()),
                    **proc_status(),
                    **mallinfo(),
                }
            if saveall[1] and it >= saveall[0] and "saving" not in state:  # keep all garbage
                gc.collect()
                gc.set_debug(gc.DEBUG_SAVEALL)
                state["saving"] = it
            elif "saving" in state and "saved" not in state and it >= state["saving"] + saveall[1]:
                gc.collect()
                gc.set_debug(0)
                state["saved"] = True
                row["garbage"] = garbage_summary(gc.garbage, it - state["saving"])
                gc.garbage.clear()
            f.write(json.dumps(row) + "\n")
            f.flush()
            if tracemalloc.is_tracing() and now >= next_snap:
                next_snap = now + snap_every
                snap = tracemalloc.take_snapshot().filter_traces(
                    [tracemalloc.Filter(False, tracemalloc.__file__)]
                )
                types = Counter(type(o).__name__ for o in gc.get_objects())
                if base_snap is None:
                    base_snap, base_types = snap, types
                else:
                    diff = snap.compare_to(base_snap, "traceback")[:12]
                    grow = (types - base_types).most_common(15)
                    f.write(json.dumps({
                        "snap": True, "t": round(now, 2), "it": it,
                        "top": [
                            {"size_diff": s.size_diff, "count_diff": s.count_diff,
                             "size": s.size, "where": s.traceback.format()[-12:]}
                            for s in diff
                        ],
                        "types_grown": grow,
                        "traced_total": sum(s.size for s in snap.statistics("filename")),
                    }) + "\n")  # fmt: skip
                    f.flush()
                del snap
            time.sleep(every)


def main() -> int:
    """Start the probe thread, run ``navrl`` with the arguments after ``--``, trim, exit."""
    argv = sys.argv[1:]
    cut = argv.index("--")
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("--every", type=float, default=10.0)
    p.add_argument("--snap-every", type=float, default=300.0)
    p.add_argument("--trace-from", type=int, default=10**9)
    p.add_argument("--trim-every", type=float, default=0.0)
    p.add_argument("--collect-every", type=float, default=0.0)
    p.add_argument("--saveall", type=int, nargs=2, default=(0, 0), metavar=("FROM", "ITS"))
    a = p.parse_args(argv[:cut])
    rest = argv[cut + 1 :]
    run = Path(rest[rest.index("--run-dir") + 1])
    out = Path(a.out)
    th = threading.Thread(
        target=probe,
        args=(
            out,
            run,
            a.every,
            a.snap_every,
            a.trace_from,
            a.trim_every,
            a.collect_every,
            tuple(a.saveall),
        ),  # fmt: skip
        daemon=True,
    )
    th.start()
    from rl_service.app.cli.main import main as navrl

    rc = navrl(rest)
    before = proc_status()["VmRSS"]
    info = mallinfo()
    _libc.malloc_trim(0)
    after = proc_status()["VmRSS"]
    with out.open("a") as f:
        f.write(json.dumps({"end": True, "rss_before_trim_kb": before,
                            "rss_after_trim_kb": after, **info}) + "\n")  # fmt: skip
    return rc


if __name__ == "__main__":
    sys.exit(main())
