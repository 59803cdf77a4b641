"""Scene-clustered standard errors of evaluation means and of paired differences between arms.

An evaluation's rows (one per episode and sample, :func:`learner.eval.evaluate.run_episodes`)
are not independent: the episodes of a family spread over a few scenes (25 by default), and
a hard scene is hard for every episode in it, so the SE of a mean over rows that treats them
as independent is too small. Here the unit of independence is the scene (``scene_id``).

The cluster-robust (sandwich, CR1) SE of a mean ``m = sum_i y_i / n`` over ``n`` rows in
``G`` clusters, with per-cluster sums of residuals ``S_g = sum_{i in g} (y_i - m)``::

    se(m)^2 = G / (G - 1) * sum_g S_g^2 / n^2

(one row per cluster: ``s^2 / n``, the usual SE; ``G < 2``: undefined, NaN). A paired
difference between two arms evaluated on the same rows (the same family, episode seed and
sample index, hence the same scene and, with keyed sampling noise, the same random
numbers) is the mean of the per-row differences ``d_i = a_i - b_i``, and its SE is the same
formula on ``d``: the per-scene sums of differences ``S_g = sum_{i in g} (d_i - mean d)``.

Clusters over all families are the scene ids themselves, pooled across families: the three
families' val-unseen episodes share one scene rotation, and a scene's difficulty may carry
over between tasks, so the overall SE allows for that dependence too (more conservative
than clustering by (family, scene)).

Offers:
    clustered_mean, paired_contrast, summary, row_key; METRICS (table metric -> record key).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Hashable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from rl_service.families import family_names

__all__ = ["METRICS", "clustered_mean", "paired_contrast", "row_key", "summary"]

METRICS = {"SR": "success", "reward": "reward"}  # table metric -> record key


def clustered_mean(values: Sequence[float], clusters: Sequence[Hashable]) -> dict[str, float]:
    """Mean of ``values`` with its cluster-robust SE (the module docstring's formula).

    Args:
        values: One value per row.
        clusters: The cluster (scene) of each row.

    Returns:
        ``{"mean", "se", "z", "n", "clusters"}``: ``z = mean / se`` (0 for a zero mean with
        a zero SE, +-inf for a nonzero mean with a zero SE); ``se`` NaN with fewer than two
        clusters; all NaN (n 0) for no rows.

    Raises:
        ValueError: ``values`` and ``clusters`` of different lengths.
    """
    y = np.asarray(values, dtype=np.float64)
    if len(clusters) != y.size:
        raise ValueError(f"clusters: expected {y.size} (one per value), got {len(clusters)}")
    n = int(y.size)
    if n == 0:
        nan = float("nan")
        return {"mean": nan, "se": nan, "z": nan, "n": 0, "clusters": 0}
    mean = float(y.mean())
    sums: dict[Hashable, float] = defaultdict(float)
    for v, g in zip(y - mean, clusters, strict=True):
        sums[g] += float(v)
    groups = len(sums)
    if groups < 2:
        se = float("nan")
    else:
        s = np.fromiter(sums.values(), dtype=np.float64)
        se = math.sqrt(groups / (groups - 1) * float(np.sum(s * s)) / n**2)
    return {"mean": mean, "se": se, "z": _z(mean, se), "n": n, "clusters": groups}


def _z(mean: float, se: float) -> float:
    if se != se:
        return float("nan")
    if se == 0:
        return 0.0 if mean == 0 else math.copysign(math.inf, mean)
    return mean / se


def row_key(row: Mapping[str, Any]) -> tuple[str, int, int]:
    """A row's identity across arms: ``(family, episode seed, sample index)``."""
    return str(row["family"]), int(row["seed"]), int(row.get("sample", 0))


def _rows(records: Mapping[str, list[dict]] | Iterable[dict]) -> list[dict]:
    """Flat rows with their ``family``: from ``family -> rows`` (eval.json) or a flat list."""
    if isinstance(records, Mapping):
        return [{"family": fam, **r} for fam, rs in records.items() for r in rs]
    rows = list(records)
    missing = [i for i, r in enumerate(rows) if "family" not in r]
    if missing:
        raise ValueError(
            f"rows: a flat list needs a 'family' in every row (row {missing[0]} has none); "
            "pass the eval.json records (family -> rows) instead"
        )
    return rows


def _index(rows: list[dict], arm: str) -> dict[tuple, dict]:
    out: dict[tuple, dict] = {}
    for r in rows:
        key = row_key(r)
        if key in out:
            raise ValueError(f"{arm}: row {key} (family, seed, sample) appears twice")
        out[key] = r
    return out


def _ordered(families: Iterable[str]) -> list[str]:
    """Families in registry order, any unknown ones after them."""
    fams = set(families)
    known = [f for f in family_names() if f in fams]
    return known + sorted(fams - set(known))


def summary(
    records: Mapping[str, list[dict]] | Iterable[dict],
    metrics: Mapping[str, str] = METRICS,
    cluster: str = "scene_id",
) -> dict[str, Any]:
    """Per family and over all rows: rows, episodes, samples, scenes, each metric ± clustered SE.

    Args:
        records: ``family -> rows`` (as :func:`learner.eval.evaluate.run_agent` returns) or
            a flat list of rows that carry their ``family``.
        metrics: Table name -> record key (default SR from ``success``, ``reward``).
        cluster: The record key of the cluster (the scene).

    Returns:
        ``{family | "all": {"rows", "episodes", "samples", "scenes", <metric>:
        clustered_mean(...)}}``; ``samples`` is the largest number of rows of one episode.
    """
    rows = _rows(records)
    out: dict[str, Any] = {}
    groups = {f: [r for r in rows if r["family"] == f] for f in _ordered(r["family"] for r in rows)}
    for name, sub in {**groups, "all": rows}.items():
        per_episode: dict[tuple, int] = defaultdict(int)
        for r in sub:
            per_episode[(r["family"], int(r["seed"]))] += 1
        scenes = [r[cluster] for r in sub]
        entry: dict[str, Any] = {
            "rows": len(sub),
            "episodes": len(per_episode),
            "samples": max(per_episode.values(), default=0),
            "scenes": len(set(scenes)),
        }
        for table, key in metrics.items():
            entry[table] = clustered_mean([float(r[key]) for r in sub], scenes)
        out[name] = entry
    return out


def paired_contrast(
    rows_a: Mapping[str, list[dict]] | Iterable[dict],
    rows_b: Mapping[str, list[dict]] | Iterable[dict],
    metrics: Mapping[str, str] = METRICS,
    cluster: str = "scene_id",
) -> dict[str, Any]:
    """Paired difference ``a - b`` between two arms on their common rows, scene-clustered SEs.

    Rows pair by :func:`row_key` (family, episode seed, sample index); each difference
    ``d_i = a_i - b_i`` is one row's, and its SE is :func:`clustered_mean` of the ``d_i``
    by scene (per-scene sums of differences; overall, scenes pooled across families).

    Args:
        rows_a: Arm a's rows: ``family -> rows`` (the ``records`` of an eval.json) or a flat
            list of rows with ``family``; each row has ``seed``, ``sample`` (0 if absent),
            ``scene_id`` and the metrics' keys.
        rows_b: Arm b's rows, the same way.
        metrics: Table name -> record key (default ``{"SR": "success", "reward": "reward"}``).
        cluster: The record key of the cluster.

    Returns:
        ``{"rows": paired rows, "unpaired": {"a": n, "b": n}, "by": {family | "all":
        {<metric>: {"mean", "se", "z", "n", "clusters", "a", "b"}}}}``: ``mean`` the mean
        difference, ``a`` / ``b`` the arms' means over the same rows; families in registry
        order, then ``all``.

    Raises:
        ValueError: A row twice in one arm, a flat row without ``family``, or a paired row
            whose scene differs between the arms (the arms did not see the same episode:
            another split, scene rotation or camera setting).
    """
    a, b = _index(_rows(rows_a), "rows_a"), _index(_rows(rows_b), "rows_b")
    common = [k for k in a if k in b]
    for k in common:
        if a[k][cluster] != b[k][cluster]:
            raise ValueError(
                f"row {k}: {cluster} {a[k][cluster]!r} in rows_a but {b[k][cluster]!r} in "
                "rows_b: the arms were not evaluated on the same episodes (split, scenes, "
                "sim.randomize_camera)"
            )
    by: dict[str, Any] = {}
    groups = {f: [k for k in common if k[0] == f] for f in _ordered(k[0] for k in common)}
    for name, keys in {**groups, "all": common}.items():
        scenes = [a[k][cluster] for k in keys]
        entry = {}
        for table, key in metrics.items():
            va = np.array([float(a[k][key]) for k in keys])
            vb = np.array([float(b[k][key]) for k in keys])
            res = clustered_mean(va - vb, scenes)
            nan = float("nan")
            res["a"] = float(va.mean()) if keys else nan
            res["b"] = float(vb.mean()) if keys else nan
            entry[table] = res
        by[name] = entry
    return {
        "rows": len(common),
        "unpaired": {"a": len(a) - len(common), "b": len(b) - len(common)},
        "by": by,
    }
