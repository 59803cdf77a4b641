"""Slopes per iteration of ``probe_learner.py``'s samples (issue 29: the learner's RSS).

Usage::

    python docs/results/issue29/probe_fit.py ROOT/probe.jsonl [--from IT]

For each figure (VmRSS, RssAnon, glibc heap in use / free / mmap'd, pymalloc blocks, gc
objects, tracemalloc's traced bytes less nothing: traced is what the traced allocations
hold) prints first / last value and the least-squares slope in bytes (or count) per
iteration with its standard error, over the samples from iteration ``--from`` and over
their second half; then the top growers of the last tracemalloc snapshot line.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

FIGURES = {  # name: (key, scale to bytes)
    "VmRSS": ("VmRSS", 1024),
    "RssAnon": ("RssAnon", 1024),
    "RssFile": ("RssFile", 1024),
    "heap_arena": ("m_arena", 1),
    "heap_in_use": ("m_uordblks", 1),
    "heap_free": ("m_fordblks", 1),
    "mmap_chunks": ("m_hblkhd", 1),
    "py_blocks": ("py_blocks", 1),
    "gc_objects": ("gc_objects", 1),
    "traced": ("traced", 1),
    "tracemalloc_own": ("tracemalloc_overhead", 1),
}


def ols(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Slope and its standard error (iid residuals)."""
    xc = x - x.mean()
    b = float(xc @ (y - y.mean()) / (xc @ xc))
    e = y - y.mean() - b * xc
    se = float(np.sqrt(e @ e / (len(x) - 2) / (xc @ xc)))
    return b, se


def main() -> None:
    """Print the fits of one probe file."""
    p = argparse.ArgumentParser()
    p.add_argument("probe")
    p.add_argument("--from", dest="start", type=int, default=500)
    a = p.parse_args()
    rows, snaps = [], []
    for line in open(a.probe):
        r = json.loads(line)
        (snaps if r.get("snap") else rows).append(r)
    rows = [r for r in rows if "it" in r and r["it"] >= a.start]
    print(f"{len(rows)} samples, iterations {rows[0]['it']} .. {rows[-1]['it']}")
    for name, (key, scale) in FIGURES.items():
        pts = [(r["it"], r[key] * scale) for r in rows if key in r]
        if len(pts) < 6:
            continue
        x, y = (np.array(v, float) for v in zip(*pts, strict=True))
        b, se = ols(x, y)
        half = x >= (x[0] + x[-1]) / 2
        b2, se2 = ols(x[half], y[half])
        print(
            f"{name:16s} {y[0]:14,.0f} -> {y[-1]:14,.0f}  per it {b:10.1f} +- {se:6.1f}"
            f"   2nd half {b2:10.1f} +- {se2:6.1f}"
        )
    if snaps:
        s = snaps[-1]
        print(f"\nlast snapshot at iteration {s['it']} (vs the first):")
        for t in s["top"][:8]:
            print(f"  {t['size_diff']:+10,d} B {t['count_diff']:+7d} blocks  {t['where'][-2:]}")
        print("  types grown:", s["types_grown"][:10])


if __name__ == "__main__":
    main()
