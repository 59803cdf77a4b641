"""``navrl trial``: does GRPO improve the supervised policy? A controlled, paired trial.

Three arms start from the same SFT checkpoint:

- ``sft``: the checkpoint itself;
- ``grpo``: ``learner.iterations`` GRPO iterations on the real fleet (router, simulator
  workers, inference server, learner under supervisord);
- ``placebo``: the same run (same config, seeds and budget) with ``learner.grpo.placebo``:
  advantages permuted at random within each group, so the updates carry the same noise and
  KL drift as GRPO's but no signal.

GRPO and placebo are each trained ``train_seeds`` times, with training seeds
``0..train_seeds-1`` (``learner.seed``: the pool draws, decision subsets, permutations;
:mod:`learner.grpo.seeds`); the GRPO and placebo runs of one seed draw the same pool
entries. Every arm (SFT once, each run) is then scored on the same val-unseen episodes (the
same episode seeds, ``episodes`` per task family), greedily and with ``samples`` sampled
rollouts per episode, in task-family processes. The sampling noise of every token is keyed
by (episode, sample index, decision step, position) (common random numbers,
:func:`rl_service.policy.decoding.keyed_gumbel`): two arms that agree on a decision draw
the same tokens there, so their paired difference carries only what their policies change.

Per training seed s the paired contrasts ``grpo_s - placebo_s``, ``grpo_s - sft`` and
``placebo_s - sft`` come from :func:`seed_contrasts`: rows paired by (family, episode seed,
sample index), SEs clustered by scene (:mod:`learner.eval.stats`; the evaluation's noise
only). Pooled over seeds (:func:`pool_seeds`): the mean of the per-seed
contrasts, with ``se = sd(per-seed contrasts, ddof 1) / sqrt(N)`` (the spread between
training runs, which already holds each run's evaluation noise) and, beside it, ``eval_se``:
the mean of the per-seed evaluation SEs. The target rule is read on the pooled contrasts.

Every stage (each training run, each evaluation of each arm and mode) writes its output
before the next starts and is skipped when that output exists; an interrupted training
run resumes from its run folder's ``learner_state.json`` (the learner's own resume). So a
trial killed at any point resumes by running the same command; a larger ``--train-seeds``
or ``--samples`` adds stages to a finished trial. A rerun with another config, checkpoint,
tokenizer, pool, episode count or scene count is refused (``trial_stamp.json``).

Layout of ``out``::

    trial_config.yaml           the resolved config (the command to resume is its first line)
    trial_stamp.json            what every stage depends on (a rerun must match it)
    grpo/seed<s>/, placebo/seed<s>/
                                the training runs (metrics.jsonl, learner_state.json, ckpt/,
                                policy_latest.safetensors, fleet.yaml, logs)
    eval/sft/<mode>/, eval/<arm>/seed<s>/<mode>/
                                eval.json, eval.md per arm and mode (greedy, sampled<K>)
    trial.json, trial.md        the analysis (rewritten after each seed); reward.png, sr.png

``trial.json`` (``schema`` :data:`SCHEMA`)::

    {"schema", "title", "config": {..., "train_seeds"}, "seeds": [0, 1, ...],
     "per_seed": [{"seed", "arms": {arm: {decoding: {family: {metric: {mean, se, n}}}}},
                   "contrasts": {name: {decoding: {family: {metric: {mean, se, n, z}}}}},
                   "training": {arm: noise_scale summary}, "runs": {arm: run folder}}],
     "pooled": {"arms": {arm: {decoding: {family: {metric: {mean, se, n_seeds}}}}},
                "contrasts": {name: {decoding: {family: {metric: POOLED}}}}},
     "target": {"met", "placebo": {...}, "sft": {...}, "rule"}, "plots": [...]}

with ``POOLED = {mean, se, eval_se, z, n_seeds, df, per_seed: [mean of each seed]}``
(strict JSON: a value that is not finite, such as the SE of one seed, is null),
``decoding`` ``greedy`` or ``sampled``, ``family`` a task family or ``all``, ``metric``
``success`` or ``reward``, contrast names ``grpo-sft``, ``grpo-placebo``, ``placebo-sft``.

Offers:
    run_trial, analyse, seed_contrasts, pool_seeds, target, markdown, ARMS, SCHEMA.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rl_service.config import NavrlConfig, dump_config
from rl_service.families import family_names

__all__ = [
    "ARMS",
    "SCHEMA",
    "analyse",
    "markdown",
    "pool_seeds",
    "run_trial",
    "seed_contrasts",
    "target",
]

ARMS = ("sft", "grpo", "placebo")
TASKS = family_names()
METRICS = ("success", "reward")  # per episode: SR and the terminal reward
CONTRASTS = (("grpo", "sft"), ("grpo", "placebo"), ("placebo", "sft"))
TRAINED = ("grpo", "placebo")
SCHEMA = "navrl-trial-2"
SFT_GAIN = 0.03  # the target's sampled GRPO - SFT SR overall (3 points)
STAMP_KEYS = ("config", "checkpoint", "tokenizer", "pool", "episodes", "scenes")


def _log(msg: str) -> None:
    print(f"[trial] {msg}", file=sys.stderr, flush=True)


def _train(cfg: NavrlConfig, out: Path, arm: str, seed: int, checkpoint, tokenizer, pool) -> Path:
    """One training run (``arm`` with ``learner.seed = seed``) on the fleet; its run folder.

    Skipped when the run folder's ``learner_state.json`` has every iteration; otherwise the
    learner resumes from that state (or starts, without one).
    """
    from learner.grpo.runstate import read_iteration
    from rl_service.app.fleet import launch

    run = out / arm / f"seed{seed}"
    fleet = replace(
        cfg.fleet,
        run_dir=str(run),
        sft_checkpoint=str(checkpoint),
        tokenizer=str(tokenizer),
        pool=str(pool),
    )
    grpo = replace(cfg.learner.grpo, placebo=arm == "placebo")
    learner = replace(cfg.learner, grpo=grpo, seed=seed)
    arm_cfg = replace(cfg, fleet=fleet, learner=learner)
    total = arm_cfg.learner.iterations
    done = read_iteration(run)
    if done >= total:
        return run
    run.mkdir(parents=True, exist_ok=True)
    path = run / "fleet.yaml"
    path.write_text(f"# navrl up {path}\n" + dump_config(arm_cfg))
    what = "resuming" if done else "training"
    _log(f"{arm} seed {seed}: {what}, iterations {done}/{total}")
    shown = [done]

    def progress() -> None:
        now = read_iteration(run, from_metrics=True)
        if now > shown[0]:
            shown[0] = now
            _log(f"{arm} seed {seed}: iteration {now}/{total}")

    launch.run_learner(arm_cfg, path, progress)
    if read_iteration(run) < total:
        raise RuntimeError(
            f"{arm} seed {seed}: the learner exited after {read_iteration(run)}/{total}"
        )
    return run


def _evaluate(
    cfg, label: str, checkpoint, tokenizer, folder: Path, mode: str, episodes, scenes, workers
):
    """One arm's records in one mode, from disk if done.

    ``greedy``, or ``sampled<K>``: K sampled rollouts per episode with keyed sampling noise
    (:func:`rl_service.policy.decoding.keyed_gumbel`: the same random numbers for every arm
    on the same episode, sample index and decision).
    """
    from learner.eval.agent import PolicyAgent
    from learner.eval.evaluate import run_families
    from learner.eval.tables import evaluate, write_report
    from rl_service.policy import load_any
    from rl_service.tokens.rvq import RVQTokenizer

    done = folder / "eval.json"
    if done.is_file():
        return json.loads(done.read_text())["records"]
    sample = mode != "greedy"
    samples = int(mode.removeprefix("sampled")) if sample else 1
    seed = 0

    def make_agent():
        return PolicyAgent(
            load_any(checkpoint, cfg),
            RVQTokenizer.load(tokenizer),
            greedy=not sample,
            seed=seed,
            temperature=cfg.inference.temperature,
            greedy_l0=cfg.inference.greedy_l0,
        )

    _log(f"evaluating {label} ({mode}) on {episodes} val-unseen episodes per family")
    records = run_families(
        make_agent, cfg, tokenizer, checkpoint, folder, workers, TASKS, "val_unseen",
        episodes, scenes, sample, seed, samples,
    )  # fmt: skip
    write_report(evaluate(records), records, folder, f"{label} ({mode})")
    return records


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


def pool_seeds(per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """The contrasts and arms pooled over training seeds.

    Per contrast, decoding, family and metric: ``mean`` the mean of the per-seed contrasts,
    ``se = sd(per-seed contrasts, ddof 1) / sqrt(N)`` (between training runs: it holds each
    run's evaluation noise too), ``eval_se`` the mean of the per-seed (evaluation) SEs,
    ``z = mean / se`` (None without a finite SE), ``n_seeds``, ``df = N - 1`` and
    ``per_seed`` (each seed's mean). Arms: the mean over seeds of each run's value with the
    same between-run SE; ``sft``, one checkpoint, keeps its evaluation SE (``n_seeds`` 1).

    Args:
        per_seed: ``[{"seed", "arms", "contrasts"}, ...]``, each as :func:`run_trial` builds
            it (``arms`` from :func:`analyse`, ``contrasts`` from :func:`seed_contrasts`).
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
                    mean, se = _spread([c["mean"] for c in cells])
                    evals = [c["se"] for c in cells if np.isfinite(c.get("se", np.nan))]
                    z = mean / se if np.isfinite(se) and se > 0 else None
                    contrasts[name][dec][fam][m] = _finite(
                        {
                            "mean": mean,
                            "se": se,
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


def _fmt(d: dict[str, float], pct: bool) -> str:
    scale = 100 if pct else 1
    mean, se = d.get("mean"), d.get("se")
    if mean is None or not np.isfinite(mean):
        return "-"
    if se is None or not np.isfinite(se):
        return f"{scale * mean:.1f}" if pct else f"{mean:.3f}"
    return f"{scale * mean:.1f} ± {scale * se:.1f}" if pct else f"{mean:.3f} ± {se:.3f}"


def _z(d: dict[str, float]) -> str:
    z = d.get("z")
    return "-" if z is None else f"{z:.1f}"


def _pm_of(n: dict[str, Any]):
    """``k -> "mean ± se"`` of a noise_scale summary."""

    def pm(k: str) -> str:
        v, se = n.get(f"{k}_mean"), n.get(f"{k}_se")
        if v is None:
            return "-"
        return f"{v:.4g}" if se is None else f"{v:.4g} ± {se:.2g}"

    return pm


def _met(part: dict[str, Any]) -> str:
    return "met" if part["met"] else "not met"


def _metric_name(m: str) -> str:
    return "SR" if m == "success" else "reward"


def _arm_table(arms: dict[str, Any], dec: str, families) -> list[str]:
    lines = ["| arm | metric | " + " | ".join(families) + " |"]
    lines.append("|---|---|" + "---|" * len(families))
    for arm, by_dec in arms.items():
        if not by_dec.get(dec):
            continue
        for m in METRICS:
            cells = [_fmt(by_dec[dec][f][m], m == "success") for f in families]
            lines.append(f"| {arm} | {_metric_name(m)} | " + " | ".join(cells) + " |")
    return lines


def _contrast_table(contrasts: dict[str, Any], dec: str, families, pooled: bool) -> list[str]:
    lines = ["| contrast | metric | " + " | ".join(families) + " |"]
    lines.append("|---|---|" + "---|" * len(families))
    for name, by_dec in contrasts.items():
        if dec not in by_dec:
            continue
        for m in METRICS:
            cells = []
            for f in families:
                d = by_dec[dec][f][m]
                extra = ""
                if pooled and d.get("eval_se") is not None:
                    scale = 100 if m == "success" else 1
                    digits = 1 if m == "success" else 3
                    extra = f", eval ± {scale * d['eval_se']:.{digits}f}"
                cells.append(f"{_fmt(d, m == 'success')} (z {_z(d)}{extra})")
            lines.append(f"| {name} | {_metric_name(m)} | " + " | ".join(cells) + " |")
    return lines


def markdown(report: dict[str, Any]) -> str:
    """``trial.md``: pooled arms and contrasts, each seed's contrasts, the target, training."""
    seeds = report.get("seeds", [])
    lines = [f"# GRPO trial: {report.get('title', '')}", ""]
    lines += [
        f"Training seeds {seeds} per trained arm. SR in %, reward the mean terminal reward. "
        "Per seed, contrasts are paired by episode and sample (the same val-unseen episode "
        "seeds in every arm; sampled: keyed sampling noise, the same random numbers in every "
        "arm), ± their evaluation SE clustered by scene. "
        "Pooled: the mean of the per-seed contrasts ± sd(per-seed) / sqrt(N) (between "
        "training runs, evaluation noise included), beside it the mean per-seed evaluation "
        "SE; z = mean / SE.",
        "",
    ]
    families = (*TASKS, "all")
    pooled = report.get("pooled", {"arms": {}, "contrasts": {}})
    for dec in ("greedy", "sampled"):
        lines += [f"## Pooled over seeds: {dec}", ""]
        lines += _arm_table(pooled["arms"], dec, families)
        lines.append("")
        lines += _contrast_table(pooled["contrasts"], dec, families, pooled=True)
        lines.append("")
    for row in report.get("per_seed", []):
        lines += [f"## Seed {row['seed']}", ""]
        for dec in ("greedy", "sampled"):
            if any(dec in c for c in row["contrasts"].values()):
                lines += [f"{dec.capitalize()}:", ""]
                lines += _contrast_table(row["contrasts"], dec, families, pooled=False)
                lines.append("")
    t = report.get("target")
    if t is not None:
        hits = "; ".join(
            f"{f}: {', '.join(map(_metric_name, ms))}" for f, ms in t["placebo"]["hits"].items()
        )
        gain = t["sft"]["sr_gain"]
        lines += [
            "## Target",
            "",
            f"Rule (fixed before the run): {t['rule']}.",
            "",
            f"- sampled GRPO - placebo above 2 SE: **{_met(t['placebo'])}**"
            + (f" ({hits})" if hits else ""),
            f"- sampled GRPO - SFT SR overall >= +3 points: "
            f"**{_met(t['sft'])}** "
            f"({'-' if gain is None else f'{100 * gain:+.1f}'} points)",
            f"- the target: **{_met(t)}**",
            "",
        ]
    if report.get("per_seed"):
        lines += [
            "## Training",
            "",
            "Gradient signal and noise per group (in-iteration estimate), jackknife SE over "
            "iterations.",
            "",
            "| arm | seed | iterations | signal | noise | noise scale (groups) | lower bound |",
        ]
        lines.append("|---|---|---|---|---|---|---|")
        for row in report["per_seed"]:
            for arm, n in row.get("training", {}).items():
                pm = _pm_of(n)
                groups = (
                    "-"
                    if n.get("groups") is None
                    else f"{n['groups']:.0f} ± {n.get('groups_se') or float('nan'):.0f}"
                )
                low = "-" if n.get("groups_low") is None else f"{n['groups_low']:.0f}"
                lines.append(
                    f"| {arm} | {row['seed']} | {n['iterations']} | {pm('signal')} | "
                    f"{pm('noise')} | {groups} | {low} |"
                )
        lines.append("")
    return "\n".join(lines)


def _curves(runs: dict[str, Path], out: Path) -> list[Path]:
    """Training reward and SR per iteration of every run (``label -> run``), one PNG each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rl_service.app.status import read_metrics

    paths = []
    for key, label, name in (
        ("reward_mean", "mean terminal reward", "reward"),
        ("sr", "success rate", "sr"),
    ):
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for arm, run in runs.items():
            rows = read_metrics(run)
            ax.plot(
                [r["iteration"] for r in rows if key in r],
                [r[key] for r in rows if key in r],
                label=arm,
            )
        ax.set_xlabel("GRPO iteration")
        ax.set_ylabel(f"training {label} (sampled)")
        if key == "sr":
            ax.set_ylim(0, 1)
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.legend()
        ax.set_title(f"training {label}: GRPO vs placebo, per training seed")
        fig.tight_layout()
        path = out / f"{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _plain(obj):
    """``obj`` as strict JSON values: non-finite floats (an empty family, z of no spread) None."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _stamp(out: Path, stamp: dict[str, Any]) -> None:
    """Write ``trial_stamp.json``, or check a rerun against it.

    Raises:
        ValueError: The folder holds a trial of other inputs (the keys that differ named),
            or one of the one-seed layout (``grpo/learner_state.json``).
    """
    if (out / "grpo" / "learner_state.json").is_file():
        raise ValueError(
            f"trial: {out} holds a trial of the one-seed layout (grpo/learner_state.json); "
            "expected grpo/seed<s>/: use a new --out"
        )
    path = out / "trial_stamp.json"
    if path.is_file():
        old = json.loads(path.read_text())
        differ = [k for k in STAMP_KEYS if old.get(k) != stamp[k]]
        if differ:
            raise ValueError(
                f"trial: {out} was started with other {', '.join(differ)}; rerun its own "
                f"command (first line of {out / 'trial_config.yaml'}) or use a new --out"
            )
        return
    path.write_text(json.dumps(stamp, indent=2))


def run_trial(
    cfg: NavrlConfig,
    checkpoint: str | Path,
    tokenizer: str | Path,
    pool: str | Path,
    out: str | Path,
    episodes: int = 200,
    samples: int = 4,
    workers: int = 3,
    scenes: int = 25,
    train_seeds: int = 3,
    train=None,
    evaluate=None,
) -> dict[str, Any]:
    """Train both arms per training seed, score every arm on the same episodes, analyse.

    Stage order: SFT's evaluation; then per training seed s: the GRPO and placebo runs, their
    evaluations, and ``trial.json`` / ``trial.md`` rewritten with the seeds done so far.

    Args:
        cfg: The resolved config: the learner (iterations, B, G, the loss), the fleet's
            process counts and router, inference temperature and the episode budget.
            ``learner.seed`` is set per run to its training seed.
        checkpoint: The SFT policy every arm starts from (and the KL reference).
        tokenizer: Its RVQ tokenizer.
        pool: The ``navrl pool`` file every training run draws from.
        out: The trial folder (created; reused to resume).
        episodes: Val-unseen episodes per task family (seeds ``0..episodes-1``).
        samples: Sampled rollouts per episode.
        workers: Evaluation processes (one task family each).
        scenes: Val-unseen scenes in the evaluation's rotation.
        train_seeds: Training runs per trained arm (training seeds ``0..train_seeds-1``).
        train: The training stage, ``train(cfg, out, arm, seed, checkpoint, tokenizer, pool)
            -> run folder`` (default: on the fleet, resuming; tests pass a fake).
        evaluate: The evaluation stage, ``evaluate(cfg, label, checkpoint, tokenizer, folder,
            mode, episodes, scenes, workers) -> records`` (default: skipped when
            ``folder/eval.json`` exists).

    Returns:
        The report written to ``trial.json`` (schema in the module docstring).

    Raises:
        ValueError: ``train_seeds`` < 1, or ``out`` holds a trial of other inputs.
    """
    from learner.grpo.trainer import noise_scale
    from rl_service.app.status import read_metrics

    if train_seeds < 1:
        raise ValueError(f"trial: --train-seeds expected >= 1, got {train_seeds}")
    train = train or _train
    evaluate = evaluate or _evaluate
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    text = dump_config(cfg)
    _stamp(
        out,
        {
            "config": text,
            "checkpoint": str(checkpoint),
            "tokenizer": str(tokenizer),
            "pool": str(pool),
            "episodes": episodes,
            "scenes": scenes,
        },
    )
    (out / "trial_config.yaml").write_text(
        f"# navrl trial --config {out / 'trial_config.yaml'} --checkpoint {checkpoint} "
        f"--tokenizer {tokenizer} --pool {pool} --out {out} --episodes {episodes} "
        f"--samples {samples} --scenes {scenes} --train-seeds {train_seeds}\n" + text
    )
    modes = {"greedy": "greedy", "sampled": f"sampled{samples}"}  # mode -> folder and kind

    def score(label: str, ckpt, folder: Path) -> dict[str, dict]:
        return {
            mode: evaluate(
                cfg, label, ckpt, tokenizer, folder / kind, kind, episodes, scenes, workers
            )
            for mode, kind in modes.items()
        }

    sft = score("sft", Path(checkpoint), out / "eval" / "sft")
    g = cfg.learner.grpo
    report: dict[str, Any] = {
        "schema": SCHEMA,
        "title": f"{checkpoint}, {cfg.learner.iterations} iterations of B {g.batch_seeds} x "
        f"G {g.group_size}, {train_seeds} training seeds",
        "config": {
            "episodes_per_family": episodes,
            "samples": samples,
            "scenes": scenes,
            "train_seeds": train_seeds,
            "grpo": {k: getattr(g, k) for k in g.__dataclass_fields__},
            "iterations": cfg.learner.iterations,
            "lr": g.lr,
        },
        "seeds": [],
        "per_seed": [],
    }
    runs: dict[str, Path] = {}
    for seed in range(train_seeds):
        arms = {arm: train(cfg, out, arm, seed, checkpoint, tokenizer, pool) for arm in TRAINED}
        evals = {"sft": sft}
        for arm, run in arms.items():
            runs[f"{arm} s{seed}"] = run
            evals[arm] = score(
                f"{arm} seed {seed}",
                run / "policy_latest.safetensors",
                out / "eval" / arm / f"seed{seed}",
            )
        report["seeds"].append(seed)
        report["per_seed"].append(
            {
                "seed": seed,
                "arms": analyse(evals)["arms"],
                "contrasts": seed_contrasts(evals),
                "training": {a: noise_scale(read_metrics(r)) for a, r in arms.items()},
                "runs": {a: str(r) for a, r in arms.items()},
            }
        )
        report["pooled"] = pool_seeds(report["per_seed"])
        report["target"] = target(report["pooled"]["contrasts"])
        report["plots"] = [str(p) for p in _curves(runs, out)]
        (out / "trial.json").write_text(json.dumps(_plain(report), indent=2, allow_nan=False))
        (out / "trial.md").write_text(markdown(report))
        _log(f"seed {seed}: written {out / 'trial.md'} ({seed + 1}/{train_seeds} seeds)")
    return report
