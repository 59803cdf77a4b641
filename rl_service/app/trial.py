"""``navrl trial``: does GRPO improve the supervised policy? A controlled, paired trial.

Three arms start from the same SFT checkpoint:

- ``sft``: the checkpoint itself;
- ``grpo``: ``learner.iterations`` GRPO iterations on the real fleet (router, simulator
  workers, inference server, learner under supervisord);
- ``placebo``: the same run (same config, seeds and budget) with ``learner.grpo.placebo``:
  advantages permuted at random within each group, so the updates carry the same noise and
  KL drift as GRPO's but no signal.

Each arm is then scored on the same val-unseen episodes (the same episode seeds for all
three, ``episodes`` per task family), greedily and with ``samples`` sampled rollouts per
episode (sampler seeds ``0..samples-1``), in task-family processes. Per episode the
sampled value is the mean over its samples; differences between arms are paired by
episode, with standard errors ``sd(d) / sqrt(n)`` over the episodes. GRPO is judged
against the placebo: a gain over SFT that the placebo shares is drift, not learning.

Every stage writes its output before the next starts and is skipped when that output
exists, so a trial killed at any point resumes by running the same command (a training arm
resumes from its learner checkpoint).

Layout of ``out``::

    trial_config.yaml          the resolved config (the command to resume is its first line)
    grpo/, placebo/            the two runs (metrics.jsonl, policy_latest.safetensors, logs)
    eval/<arm>/<mode>/         eval.json, eval.md per arm and mode (greedy, sample0, ...)
    trial.json, trial.md       the analysis; reward.png, sr.png the training curves

Offers:
    run_trial, analyse, paired, markdown, ARMS.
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

__all__ = ["ARMS", "analyse", "markdown", "paired", "run_trial"]

ARMS = ("sft", "grpo", "placebo")
TASKS = family_names()
METRICS = ("success", "reward")  # per episode: SR and the terminal reward
CONTRASTS = (("grpo", "sft"), ("grpo", "placebo"), ("placebo", "sft"))


def _log(msg: str) -> None:
    print(f"[trial] {msg}", file=sys.stderr, flush=True)


def _train(cfg: NavrlConfig, out: Path, arm: str, checkpoint, tokenizer, pool) -> Path:
    """Run one training arm on the fleet (resumes its learner state); returns its run folder."""
    from learner.grpo.runstate import read_iteration
    from rl_service.app.fleet.launch import run_learner

    run = out / arm
    fleet = replace(
        cfg.fleet,
        run_dir=str(run),
        sft_checkpoint=str(checkpoint),
        tokenizer=str(tokenizer),
        pool=str(pool),
    )
    grpo = replace(cfg.learner.grpo, placebo=arm == "placebo")
    arm_cfg = replace(cfg, fleet=fleet, learner=replace(cfg.learner, grpo=grpo))
    total = arm_cfg.learner.iterations
    done = read_iteration(run)
    if done >= total:
        return run
    run.mkdir(parents=True, exist_ok=True)
    path = run / "fleet.yaml"
    path.write_text(f"# navrl up {path}\n" + dump_config(arm_cfg))
    _log(f"{arm}: training, iterations {done}/{total}")
    shown = [done]

    def progress() -> None:
        now = read_iteration(run, from_metrics=True)
        if now > shown[0]:
            shown[0] = now
            _log(f"{arm}: iteration {now}/{total}")

    run_learner(arm_cfg, path, progress)
    if read_iteration(run) < total:
        raise RuntimeError(f"{arm}: the learner exited after {read_iteration(run)}/{total}")
    return run


def _evaluate(
    cfg, arm: str, checkpoint, tokenizer, out: Path, mode: str, episodes, scenes, workers
):
    """One arm's records in one mode (``greedy`` or ``sample<k>``), from disk if done."""
    from learner.eval.agent import PolicyAgent
    from learner.eval.evaluate import run_families
    from learner.eval.tables import evaluate, write_report
    from rl_service.policy import load_any
    from rl_service.tokens.rvq import RVQTokenizer

    folder = out / "eval" / arm / mode
    done = folder / "eval.json"
    if done.is_file():
        return json.loads(done.read_text())["records"]
    sample = mode != "greedy"
    seed = int(mode.removeprefix("sample")) if sample else 0

    def make_agent():
        return PolicyAgent(
            load_any(checkpoint, cfg),
            RVQTokenizer.load(tokenizer),
            greedy=not sample,
            seed=seed,
            temperature=cfg.inference.temperature,
            greedy_l0=cfg.inference.greedy_l0,
        )

    _log(f"evaluating {arm} ({mode}) on {episodes} val-unseen episodes per family")
    records = run_families(
        make_agent, cfg, tokenizer, checkpoint, folder, workers, TASKS, "val_unseen",
        episodes, scenes, sample, seed,
    )  # fmt: skip
    write_report(evaluate(records), records, folder, f"{arm} ({mode})")
    return records


def paired(a: dict[tuple, float], b: dict[tuple, float]) -> dict[str, float]:
    """Paired difference ``a - b`` over the episodes both have: mean, SE, n, z.

    ``se = sd(d, ddof=1) / sqrt(n)``; ``z = mean / se`` (inf for a nonzero mean with no
    spread, 0 for none at all).
    """
    keys = sorted(set(a) & set(b))
    d = np.array([a[k] - b[k] for k in keys], float)
    if len(d) < 2:
        return {
            "mean": float(d.mean()) if len(d) else float("nan"),
            "se": float("nan"),
            "n": len(d),
        }
    mean, se = float(d.mean()), float(d.std(ddof=1) / np.sqrt(len(d)))
    z = mean / se if se > 0 else (0.0 if mean == 0 else float("inf"))
    return {"mean": mean, "se": se, "n": len(d), "z": z}


def _values(records: dict[str, list[dict]], metric: str) -> dict[tuple, float]:
    """``(task, seed) -> value`` of one evaluation's records."""
    return {(t, r["seed"]): float(r[metric]) for t, rs in records.items() for r in rs}


def _sampled(runs: list[dict[str, list[dict]]], metric: str) -> dict[tuple, float]:
    """Per episode, the mean over the sampled runs that have it."""
    acc: dict[tuple, list[float]] = {}
    for rec in runs:
        for k, v in _values(rec, metric).items():
            acc.setdefault(k, []).append(v)
    return {k: float(np.mean(v)) for k, v in acc.items()}


def analyse(evals: dict[str, dict[str, dict[str, list[dict]]]]) -> dict[str, Any]:
    """Per arm, decoding and family (and ``all``): SR and mean reward; paired contrasts.

    Args:
        evals: ``arm -> mode -> task -> records`` (modes ``greedy``, ``sample0``, ...).

    Returns:
        ``{"arms": {arm: {decoding: {family: {metric: {"mean", "se", "n"}}}}},
        "contrasts": {"grpo-sft": {decoding: {family: {metric: paired(...)}}}, ...}}``
        with decoding ``greedy`` or ``sampled``.
    """
    values: dict[str, dict[str, dict[str, dict[tuple, float]]]] = {}
    for arm, modes in evals.items():
        samples = [m for k, m in sorted(modes.items()) if k.startswith("sample")]
        values[arm] = {
            "greedy": {m: _values(modes["greedy"], m) for m in METRICS}
            if "greedy" in modes
            else {},
            "sampled": {m: _sampled(samples, m) for m in METRICS} if samples else {},
        }
    families = (*TASKS, "all")

    def subset(v: dict[tuple, float], fam: str) -> dict[tuple, float]:
        return v if fam == "all" else {k: x for k, x in v.items() if k[0] == fam}

    arms = {}
    for arm, by_dec in values.items():
        arms[arm] = {}
        for dec, by_metric in by_dec.items():
            if not by_metric:  # that decoding was not evaluated
                continue
            arms[arm][dec] = {}
            for fam in families:
                row = {}
                for m, v in by_metric.items():
                    x = np.array(list(subset(v, fam).values()))
                    se = float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")
                    row[m] = {
                        "mean": float(x.mean()) if len(x) else float("nan"),
                        "se": se,
                        "n": len(x),
                    }
                arms[arm][dec][fam] = row
    contrasts = {}
    for a, b in CONTRASTS:
        if a not in values or b not in values:
            continue
        contrasts[f"{a}-{b}"] = {
            dec: {
                fam: {
                    m: paired(subset(values[a][dec][m], fam), subset(values[b][dec][m], fam))
                    for m in METRICS
                }
                for fam in families
            }
            for dec in ("greedy", "sampled")
            if values[a][dec] and values[b][dec]
        }
    return {"arms": arms, "contrasts": contrasts, "target": _target(contrasts)}


def _target(contrasts: dict) -> dict[str, Any]:
    """The issue's target: GRPO beats the placebo by > 2 paired SE in sampled reward and SR."""
    c = contrasts.get("grpo-placebo", {}).get("sampled", {})
    hits = [fam for fam, row in c.items() if all(row[m].get("z", 0.0) > 2 for m in METRICS)]
    return {"met": bool(hits), "families": hits, "rule": "sampled reward and SR, z > 2"}


def _fmt(d: dict[str, float], pct: bool) -> str:
    scale = 100 if pct else 1
    if not np.isfinite(d.get("se", np.nan)):
        return f"{scale * d['mean']:.1f}" if pct else f"{d['mean']:.3f}"
    return (
        f"{scale * d['mean']:.1f} ± {scale * d['se']:.1f}"
        if pct
        else (f"{d['mean']:.3f} ± {d['se']:.3f}")
    )


def _z(d: dict[str, float]) -> str:
    return f"{d.get('z', float('nan')):.1f}"


def _pm_of(n: dict[str, Any]):
    """``k -> "mean ± se"`` of a noise_scale summary."""

    def pm(k: str) -> str:
        v, se = n.get(f"{k}_mean"), n.get(f"{k}_se")
        return "-" if v is None else f"{v:.4g} ± {se:.2g}"

    return pm


def markdown(report: dict[str, Any]) -> str:
    """``trial.md``: the arms' tables, the paired contrasts and the gradient noise."""
    lines = [f"# GRPO trial: {report.get('title', '')}", ""]
    lines += [
        "SR in %, reward the mean terminal reward, each ± its standard error over episodes. "
        "Sampled: the mean of the samples per episode. Contrasts are paired by episode "
        "(the same val-unseen episode seeds in every arm); z = mean / SE.",
        "",
    ]
    families = (*TASKS, "all")
    for dec in ("greedy", "sampled"):
        lines += [f"## {dec.capitalize()}", "", "| arm | metric | " + " | ".join(families) + " |"]
        lines.append("|---|---|" + "---|" * len(families))
        for arm, by_dec in report["arms"].items():
            for m in METRICS:
                if dec in by_dec and by_dec[dec]:
                    cells = [_fmt(by_dec[dec][f][m], m == "success") for f in families]
                    lines.append(
                        f"| {arm} | {'SR' if m == 'success' else 'reward'} | "
                        + " | ".join(cells)
                        + " |"
                    )
        lines += ["", "| contrast | metric | " + " | ".join(families) + " |"]
        lines.append("|---|---|" + "---|" * len(families))
        for name, by_dec in report["contrasts"].items():
            for m in METRICS:
                if dec in by_dec:
                    cells = [
                        f"{_fmt(by_dec[dec][f][m], m == 'success')} (z {_z(by_dec[dec][f][m])})"
                        for f in families
                    ]
                    lines.append(
                        f"| {name} | {'SR' if m == 'success' else 'reward'} | "
                        + " | ".join(cells)
                        + " |"
                    )
        lines.append("")
    t = report["target"]
    lines += [
        "## Target",
        "",
        f"GRPO beats the placebo by more than 2 paired SE in sampled reward and SR: "
        f"**{'met' if t['met'] else 'not met'}**"
        + (f" ({', '.join(t['families'])})" if t["families"] else ""),
        "",
    ]
    if "training" in report:
        lines += [
            "## Training",
            "",
            "| arm | iterations | signal | noise | noise scale (groups) | lower bound |",
        ]
        lines.append("|---|---|---|---|---|---|")
        for arm, tr in report["training"].items():
            n = tr["noise"]

            pm = _pm_of(n)
            groups = "-" if n.get("groups") is None else f"{n['groups']:.0f} ± {n['groups_se']:.0f}"
            low = "-" if n.get("groups_low") is None else f"{n['groups_low']:.0f}"
            lines.append(
                f"| {arm} | {n['iterations']} | {pm('signal')} | {pm('noise')} | {groups} | {low} |"
            )
        lines.append("")
    return "\n".join(lines)


def _curves(runs: dict[str, Path], out: Path) -> list[Path]:
    """Training reward and SR per iteration of both arms, one PNG each."""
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
        ax.set_title(f"training {label}: GRPO vs placebo")
        fig.tight_layout()
        path = out / f"{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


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
) -> dict[str, Any]:
    """Train both arms, score the three on the same episodes, write the analysis.

    Args:
        cfg: The resolved config: the learner (iterations, B, G, the loss), the fleet's
            process counts and router, inference temperature and the episode budget.
        checkpoint: The SFT policy every arm starts from (and the KL reference).
        tokenizer: Its RVQ tokenizer.
        pool: The ``navrl pool`` file both training arms draw from.
        out: The trial folder (created; reused to resume).
        episodes: Val-unseen episodes per task family (seeds ``0..episodes-1``).
        samples: Sampled rollouts per episode.
        workers: Evaluation processes (one task family each).
        scenes: Val-unseen scenes in the evaluation's rotation.

    Returns:
        The report written to ``trial.json``.
    """
    from learner.grpo.trainer import noise_scale
    from rl_service.app.status import read_metrics

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "trial_config.yaml").write_text(
        f"# navrl trial --config {out / 'trial_config.yaml'} --checkpoint {checkpoint} "
        f"--tokenizer {tokenizer} --pool {pool} --out {out} --episodes {episodes} "
        f"--samples {samples}\n" + dump_config(cfg)
    )
    runs = {arm: _train(cfg, out, arm, checkpoint, tokenizer, pool) for arm in ("grpo", "placebo")}
    ckpts = {
        "sft": Path(checkpoint),
        **{a: r / "policy_latest.safetensors" for a, r in runs.items()},
    }
    modes = ["greedy", *(f"sample{k}" for k in range(samples))]
    evals: dict[str, dict[str, dict]] = {arm: {} for arm in ARMS}
    for mode in modes:  # mode by mode, every arm: a cut-short trial still pairs its arms
        for arm in ARMS:
            evals[arm][mode] = _evaluate(
                cfg, arm, ckpts[arm], tokenizer, out, mode, episodes, scenes, workers
            )
    report = analyse(evals)
    g = cfg.learner.grpo
    report["title"] = (
        f"{checkpoint}, {cfg.learner.iterations} iterations of B {g.batch_seeds} x G {g.group_size}"
    )
    report["training"] = {
        arm: {"noise": noise_scale(read_metrics(run)), "iterations": len(read_metrics(run))}
        for arm, run in runs.items()
    }
    report["config"] = {
        "episodes_per_family": episodes,
        "samples": samples,
        "grpo": {k: getattr(cfg.learner.grpo, k) for k in cfg.learner.grpo.__dataclass_fields__},
        "iterations": cfg.learner.iterations,
        "lr": cfg.learner.grpo.lr,
    }
    report["plots"] = [str(p) for p in _curves(runs, out)]
    (out / "trial.json").write_text(json.dumps(report, indent=2, default=list))
    (out / "trial.md").write_text(markdown(report))
    return report
