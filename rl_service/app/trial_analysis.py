"""The numbers of ``navrl trial``: per-seed paired contrasts, pooled over seeds, the target.

The records of each arm (:mod:`rl_service.app.trial` evaluates them) are read per decoding
(``greedy``, ``sampled``) and task family (and ``all``): :func:`analyse` gives each arm's SR
and mean terminal reward with SEs clustered by scene (:mod:`learner.eval.stats`) and the
paired contrasts ``grpo - sft``, ``grpo - placebo`` and ``placebo - sft``, rows paired by
(family, episode seed, sample index); :func:`seed_contrasts` is one training seed's contrasts
(the evaluation's noise only). :func:`pool_seeds` pools them over training seeds: the mean of
the per-seed contrasts ``d = mean_s d_s``, whose SE has two parts::

    se^2 = between_se^2 + episode_se^2
    between_se = sd(d_1..d_N, ddof 1) / sqrt(N)       (training runs)
    episode_se = clustered SE of the per-row differences averaged over seeds (episodes)

Every seed is scored on the same episodes, so the spread between seeds holds the training
runs' variance and the rows' sampling noise (rollouts) but not the variance of drawing those
episodes, which all seeds share; :func:`episode_spread` measures that part (the scene-
clustered SE, :mod:`learner.eval.stats`, of ``(1/N) sum_s d_s(row)``). With a two-way model
(seed, episode, their interaction) the sum is the variance of ``d`` plus the interaction's
share once more: conservative by that term. Beside them ``eval_se``, the mean of the
per-seed evaluation SEs. :func:`target` reads the rule fixed before the run on (pooled)
contrasts.

Offers:
    analyse, seed_contrasts, episode_spread, pool_seeds, target; ARMS, TASKS, METRICS,
    CONTRASTS, SFT_GAIN.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rl_service.families import family_names

__all__ = [
    "ARMS",
    "CONTRASTS",
    "METRICS",
    "SFT_GAIN",
    "TASKS",
    "analyse",
    "episode_spread",
    "pool_seeds",
    "seed_contrasts",
    "target",
]

ARMS = ("sft", "grpo", "placebo")
TASKS = family_names()
METRICS = ("success", "reward")  # per episode: SR and the terminal reward
CONTRASTS = (("grpo", "sft"), ("grpo", "placebo"), ("placebo", "sft"))
SFT_GAIN = 0.03  # the target's sampled GRPO - SFT SR overall (3 points)


def _decoding_rows(modes: dict[str, dict[str, list[dict]]], dec: str) -> list[dict] | None:
    """One arm's flat rows of one decoding (``greedy`` or ``sampled``), None if not evaluated.

    ``sampled`` is the ``sampled`` mode's rows (one per episode and sample index, keyed
    sampling noise); a trial folder from before keeps one mode per sample (``sample<k>``),
    whose rows get ``sample = k``.
    """
    if dec == "greedy":
        rec = modes.get("greedy")
        return None if rec is None else [{"family": f, **r} for f, rs in rec.items() for r in rs]
    if "sampled" in modes:
        return [{"family": f, **r} for f, rs in modes["sampled"].items() for r in rs]
    old = sorted(
        (int(k.removeprefix("sample")), m) for k, m in modes.items() if k.startswith("sample")
    )
    if not old:
        return None
    return [{"family": f, **r, "sample": k} for k, m in old for f, rs in m.items() for r in rs]


def _cell(res: dict[str, Any]) -> dict[str, Any]:
    """A table cell from :func:`learner.eval.stats.clustered_mean` (or a paired contrast)."""
    keep = ("mean", "se", "n", "z", "clusters")
    return {k: res[k] for k in keep if k in res}


def analyse(evals: dict[str, dict[str, dict[str, list[dict]]]]) -> dict[str, Any]:
    """Per arm, decoding and family (and ``all``): SR and mean reward; paired contrasts.

    Every mean's SE is clustered by scene (:mod:`learner.eval.stats`); a contrast pairs the
    rows of two arms by (family, episode seed, sample index), which with keyed sampling noise
    share their random numbers, and clusters the per-row differences by scene.

    Args:
        evals: ``arm -> mode -> task -> records`` (modes ``greedy`` and ``sampled``; an
            older trial's ``sample0``, ``sample1``, ... are read as one sampled set).

    Returns:
        ``{"arms": {arm: {decoding: {family: {metric: {"mean", "se", "n", "z", "clusters"}}}}},
        "contrasts": {"grpo-sft": {decoding: {family: {metric: {..., "z"}}}}, ...},
        "target"}`` with decoding ``greedy`` or ``sampled``, family each task family and
        ``all`` (NaN where a family has no rows).
    """
    from learner.eval.stats import clustered_mean, paired_contrast, summary

    metrics = {m: m for m in METRICS}
    families = (*TASKS, "all")
    nan = _cell(clustered_mean([], []))
    rows = {
        arm: {d: r for d in ("greedy", "sampled") if (r := _decoding_rows(modes, d))}
        for arm, modes in evals.items()
    }
    arms = {}
    for arm, by_dec in rows.items():
        arms[arm] = {}
        for dec, rs in by_dec.items():
            s = summary(rs, metrics)
            arms[arm][dec] = {
                fam: {m: _cell(s[fam][m]) if fam in s else dict(nan) for m in METRICS}
                for fam in families
            }
    contrasts = {}
    for a, b in CONTRASTS:
        if a not in rows or b not in rows:
            continue
        contrasts[f"{a}-{b}"] = {}
        for dec in ("greedy", "sampled"):
            if dec not in rows[a] or dec not in rows[b]:
                continue
            by = paired_contrast(rows[a][dec], rows[b][dec], metrics)["by"]
            contrasts[f"{a}-{b}"][dec] = {
                fam: {m: _cell(by[fam][m]) if fam in by else dict(nan) for m in METRICS}
                for fam in families
            }
    return {"arms": arms, "contrasts": contrasts, "target": target(contrasts)}


def seed_contrasts(evals: dict[str, dict[str, dict[str, list[dict]]]]) -> dict[str, Any]:
    """One training seed's paired contrasts: ``name -> decoding -> family -> metric -> row``.

    ``evals`` is ``arm -> mode -> task -> records`` of that seed's GRPO and placebo runs and
    the SFT checkpoint; a row is :func:`learner.eval.stats.paired_contrast`'s (``mean``,
    ``se`` clustered by scene, ``n`` rows, ``z``, ``clusters``): the evaluation's noise only.
    """
    return analyse(evals)["contrasts"]


def _spread(values: list[float]) -> tuple[float, float]:
    """``(mean, sd(ddof 1) / sqrt(N))`` of per-seed values (SE nan below 2 seeds)."""
    x = np.array(values, float)
    if not len(x):
        return float("nan"), float("nan")
    se = float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")
    return float(x.mean()), se


def episode_spread(seed_evals: list[dict[str, dict[str, dict[str, list[dict]]]]]) -> dict:
    """The episodes' share of a pooled contrast's SE: ``name -> decoding -> family -> metric``.

    Per contrast ``a - b`` and decoding, each row (family, episode seed, sample index) that
    every seed's two arms have gets its difference averaged over seeds, ``(1/N) sum_s
    (a_s - b_s)``; the value is the scene-clustered SE of those averages
    (:func:`learner.eval.stats.clustered_mean`, clusters pooled across families for ``all``
    as in :func:`learner.eval.stats.paired_contrast`). NaN without rows or below 2 scenes.

    Args:
        seed_evals: One ``evals`` per training seed, each ``arm -> mode -> task -> records``
            as :func:`analyse` takes it (``sft`` repeated in every seed).
    """
    from learner.eval.stats import clustered_mean, row_key

    out: dict[str, Any] = {}
    for a, b in CONTRASTS:
        for dec in ("greedy", "sampled"):
            per_seed = []  # per seed: row key -> (scene, {metric: a - b})
            for evals in seed_evals:
                ra = _decoding_rows(evals.get(a, {}), dec)
                rb = _decoding_rows(evals.get(b, {}), dec)
                if ra is None or rb is None:
                    break
                ib = {row_key(r): r for r in rb}
                per_seed.append(
                    {
                        k: (r["scene_id"], {m: float(r[m]) - float(ib[k][m]) for m in METRICS})
                        for r in ra
                        if (k := row_key(r)) in ib
                    }
                )
            if not per_seed or len(per_seed) < len(seed_evals):
                continue
            keys = [k for k in per_seed[0] if all(k in d for d in per_seed[1:])]
            cells = {}
            for fam in (*TASKS, "all"):
                ks = keys if fam == "all" else [k for k in keys if k[0] == fam]
                scenes = [per_seed[0][k][0] for k in ks]
                cells[fam] = {
                    m: clustered_mean(
                        [np.mean([d[k][1][m] for d in per_seed]) for k in ks], scenes
                    )["se"]
                    for m in METRICS
                }
            out.setdefault(f"{a}-{b}", {})[dec] = cells
    return out


def pool_seeds(per_seed: list[dict[str, Any]], episode: dict | None = None) -> dict[str, Any]:
    """The contrasts and arms pooled over training seeds.

    Per contrast, decoding, family and metric: ``mean`` the mean of the per-seed contrasts,
    ``between_se = sd(per-seed contrasts, ddof 1) / sqrt(N)`` (between training runs: it
    holds each run's rollout noise too), ``episode_se`` from ``episode`` (the episodes all
    seeds share, :func:`episode_spread`), ``se = sqrt(between_se^2 + episode_se^2)`` (the
    module docstring; ``between_se`` alone without ``episode``), ``eval_se`` the mean of the
    per-seed (evaluation) SEs, ``z = mean / se`` (None without a finite SE), ``n_seeds``,
    ``df = N - 1`` and ``per_seed`` (each seed's mean). Arms: the mean over seeds of each
    run's value with the between-run SE; ``sft``, one checkpoint, keeps its evaluation SE
    (``n_seeds`` 1).

    Args:
        per_seed: ``[{"seed", "arms", "contrasts"}, ...]``, each as
            :func:`rl_service.app.trial.run_trial` builds it (``arms`` from :func:`analyse`,
            ``contrasts`` from :func:`seed_contrasts`).
        episode: :func:`episode_spread` of the same seeds' evaluations, or None.
    """
    contrasts: dict[str, Any] = {}
    names = sorted({n for row in per_seed for n in row["contrasts"]})
    for name in names:
        rows = [row["contrasts"][name] for row in per_seed if name in row["contrasts"]]
        decs = [d for d in ("greedy", "sampled") if all(d in r for r in rows)]
        contrasts[name] = {}
        for dec in decs:
            contrasts[name][dec] = {}
            for fam in rows[0][dec]:
                contrasts[name][dec][fam] = {}
                for m in rows[0][dec][fam]:
                    cells = [r[dec][fam][m] for r in rows]
                    mean, between = _spread([c["mean"] for c in cells])
                    evals = [c["se"] for c in cells if np.isfinite(c.get("se", np.nan))]
                    ep = (episode or {}).get(name, {}).get(dec, {}).get(fam, {}).get(m)
                    ep = float("nan") if ep is None else float(ep)
                    se = math.hypot(between, ep) if episode is not None else between
                    z = mean / se if np.isfinite(se) and se > 0 else None
                    contrasts[name][dec][fam][m] = _finite(
                        {
                            "mean": mean,
                            "se": se,
                            "between_se": between,
                            "episode_se": ep,
                            "eval_se": float(np.mean(evals)) if evals else float("nan"),
                            "z": z,
                            "n_seeds": len(cells),
                            "df": len(cells) - 1,
                            "per_seed": [c["mean"] for c in cells],
                        }
                    )
    arms: dict[str, Any] = {}
    for arm in ARMS:
        runs = [row["arms"][arm] for row in per_seed if arm in row["arms"]]
        if not runs:
            continue
        if arm == "sft":  # one checkpoint, one evaluation: its own SE
            arms[arm] = {
                dec: {
                    fam: {m: {**c, "n_seeds": 1} for m, c in by_m.items()}
                    for fam, by_m in by_fam.items()
                }
                for dec, by_fam in runs[0].items()
            }
            continue
        arms[arm] = {}
        for dec in [d for d in ("greedy", "sampled") if all(d in r for r in runs)]:
            arms[arm][dec] = {}
            for fam in runs[0][dec]:
                arms[arm][dec][fam] = {}
                for m in runs[0][dec][fam]:
                    mean, se = _spread([r[dec][fam][m]["mean"] for r in runs])
                    arms[arm][dec][fam][m] = _finite({"mean": mean, "se": se, "n_seeds": len(runs)})
    return {"arms": arms, "contrasts": contrasts}


def _finite(row: dict[str, Any]) -> dict[str, Any]:
    """``row`` with its non-finite floats as None (JSON has no nan)."""
    return {k: None if isinstance(v, float) and not np.isfinite(v) else v for k, v in row.items()}


def target(contrasts: dict[str, Any]) -> dict[str, Any]:
    """The issue's target on (pooled or one run's) contrasts.

    A gain is sampled GRPO - placebo above 2 SE (``z > 2``) in SR or terminal reward,
    overall or in one family, and sampled GRPO - SFT of at least +3 SR points overall.
    """
    c = contrasts.get("grpo-placebo", {}).get("sampled", {})
    hits = {fam: [m for m in METRICS if (row[m].get("z") or 0.0) > 2] for fam, row in c.items()}
    hits = {fam: ms for fam, ms in hits.items() if ms}
    sft = contrasts.get("grpo-sft", {}).get("sampled", {}).get("all", {}).get("success", {})
    gain = sft.get("mean")
    sft_met = gain is not None and np.isfinite(gain) and gain >= SFT_GAIN
    return {
        "met": bool(hits) and bool(sft_met),
        "families": sorted(hits),
        "placebo": {"met": bool(hits), "hits": hits},
        "sft": {"met": bool(sft_met), "sr_gain": gain, "needed": SFT_GAIN},
        "rule": "sampled grpo-placebo z > 2 in SR or reward (overall or one family) and "
        "sampled grpo-sft SR overall >= +3 points",
    }
