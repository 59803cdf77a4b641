"""What ``navrl trial`` shows: ``trial.md`` and the training curves.

:func:`markdown` renders a trial report (the ``trial.json`` dict of
:func:`rl_service.app.trial.run_trial`): per decoding the arms and contrasts pooled over
training seeds, each seed's contrasts, the target and each run's gradient signal and noise.
:func:`curves` plots every run's training reward and SR per iteration.

Offers:
    markdown, curves.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rl_service.app.trial_analysis import METRICS, TASKS

__all__ = ["curves", "markdown"]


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
                if pooled:
                    scale = 100 if m == "success" else 1
                    digits = 1 if m == "success" else 3
                    parts = (
                        ("between", "between_se"),
                        ("episodes", "episode_se"),
                        ("eval", "eval_se"),
                    )
                    extra = "".join(
                        f", {label} ± {scale * d[k]:.{digits}f}"
                        for label, k in parts
                        if d.get(k) is not None
                    )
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
        "Pooled: the mean of the per-seed contrasts ± SE, SE² = between² + episodes² "
        "(between: sd(per-seed) / sqrt(N), the training runs with their rollouts; episodes: "
        "the scene-clustered SE of the per-episode differences averaged over seeds, the "
        "episodes every seed shares), beside it the two parts and the mean per-seed "
        "evaluation SE; z = mean / SE.",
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


def curves(runs: dict[str, Path], out: Path) -> list[Path]:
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
