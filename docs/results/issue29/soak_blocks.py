"""Issue 29: the two-hour soak's block table (15 blocks of 8 minutes).

Per block: every process's CPU seconds per learner iteration (the soak's series), the
learner's work per iteration from metrics.jsonl (decisions collected, update and rollout
wall seconds), its CPU ms per decision, and its CPU over the other processes' together
(the share of the fleet's work that is the learner's: flat unless the learner's own work
grows). Then each column's least-squares slope per hour over the block means, its SE and
z (``procstat.ols_slope``), and the learner's correlation with each column. Run from the
repository root, the project installed:

    python docs/results/issue29/soak_blocks.py
"""

import gzip
import json
from pathlib import Path

import numpy as np

from rl_service.app.bench.procstat import ols_slope

HERE = Path(__file__).parent
BLOCKS = 15

report = json.load(gzip.open(HERE / "soak_120min_0eb1d39.json.gz", "rt"))
rows = [json.loads(line) for line in gzip.open(HERE / "soak_120min_0eb1d39_rows.jsonl.gz", "rt")]
series, edges = report["series"], np.linspace(0.0, report["duration_s"], BLOCKS + 1)


def block_means(points):
    """The mean of each block's samples (``[seconds, value]`` pairs) by their time."""
    t, v = np.array(points, dtype=float).T
    k = np.minimum(np.searchsorted(edges, t, side="right") - 1, BLOCKS - 1)
    return np.array([v[k == i].mean() if (k == i).any() else np.nan for i in range(BLOCKS)])


cols = {}
for proc, metrics in series.items():
    key = "iteration_cpu_s" if proc == "learner" else "cpu_s_per_iteration"
    cols[proc] = block_means(metrics[key])
# iteration_s has one [sample time, wall s] per iteration from the second on: row i + 1's time
times = [t for t, _ in series["learner"]["iteration_s"]]
for field in ("decisions", "update_s", "rollout_s"):
    cols[field] = block_means([(t, rows[i + 1].get(field, 0.0)) for i, t in enumerate(times)])
cols["learner ms/dec"] = 1000.0 * cols["learner"] / cols["decisions"]
cols["fleet cpu"] = sum(cols[p] for p in series if p != "learner")
cols["learner/fleet"] = cols["learner"] / cols["fleet cpu"]

mid_h = (edges[:-1] + edges[1:]) / 2.0 / 3600.0
print("block " + "".join(f"{n:>15s}" for n in cols))
for i in range(BLOCKS):
    print(f"{i:5d} " + "".join(f"{c[i]:15.4f}" for c in cols.values()))
fits = {}
for name, y in cols.items():
    slope, se = ols_slope(list(mid_h), list(y))
    fits[name] = (slope, se, y.mean())
for label, f in (
    ("slope/h", lambda s, e, m: s),
    ("se/h", lambda s, e, m: e),
    ("z", lambda s, e, m: s / e),
    ("%/h", lambda s, e, m: 100.0 * s / m),
):
    print(f"{label:5s} " + "".join(f"{f(*fits[n]):15.4f}" for n in cols))
for name, y in cols.items():
    if name != "learner":
        print(f"corr(learner, {name}) = {np.corrcoef(cols['learner'], y)[0, 1]:.2f}")
