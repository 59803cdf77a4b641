"""Evaluation tables: per-episode records -> the paper's metrics, as JSON, markdown and a PNG.

One table per task family of :data:`rl_service.families.FAMILIES`, in registry order. Three
families have tables of their own (family-specific code, keyed by family name in
:data:`SPECIAL`): VLN (NE, OS, SR, SPL, nDTW), ObjectNav (SR, SPL, OS per seen / synonym /
unseen vocabulary), Tracking (SR, TR, CR for STT and DT, with the share of episodes that
ended on contact with a person and on losing the target). VLN and ObjectNav also split SR
by whether the goal can be seen from the episode's start spot at some heading
(``visible``) or not (``hidden``: finding it needs exploration), and by the geodesic
start-to-goal distance (``near``: under 5 m, a few metres from the success radius). Any
other family gets the generic table: episodes, SR, mean terminal reward and the metrics its
registry entry names. Plus the scene-type x instruction-type success matrix of VLN as a PNG
heatmap with counts in every cell (the paper's INSIGHT-Bench figure).

The records are rows, one per episode and sample (``navrl eval --sample`` runs 4 samples per
episode); every mean is over rows. The report adds SR and mean terminal reward per family and
overall with standard errors clustered by scene, and :func:`paired_contrast` (from
:mod:`learner.eval.stats`) gives the paired difference of two arms evaluated on the same
rows with its clustered SE, per family and overall.

Offers:
    evaluate, markdown with the LEGEND of its metrics (legend), heatmap, write_report;
    clustered_mean, paired_contrast, summary (scene-clustered SEs, from learner.eval.stats);
    METRIC_KEYS (table metric -> record key, table key), SPECIAL.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from learner.eval.stats import clustered_mean, paired_contrast, summary
from rl_service.families import Family, family_names, get_family

__all__ = ["LEGEND", "METRIC_KEYS", "SPECIAL", "evaluate", "heatmap", "legend", "markdown"]
__all__ += ["clustered_mean", "paired_contrast", "summary", "write_report"]

SCENE_ORDER = ("apartment", "house", "commercial", "institution", "outdoor")
INSTR_ORDER = ("base", "direction", "relation", "extremum", "ordinal")
NEAR_START = 5.0  # m: start-to-goal distance under which an episode is "near" (R2R: >= 5 m)

# A registry metric -> (its key in an episode record, its key in a table). A metric a
# family names that is not here is read from the record key of its own name.
METRIC_KEYS = {
    "NE": ("ne", "NE"),
    "OS": ("os", "OS"),
    "SR": ("success", "SR"),
    "SPL": ("spl", "SPL"),
    "nDTW": ("ndtw", "nDTW"),
    "TR": ("tr", "TR"),
    "CR": ("cr", "CR"),
    "CR (person)": ("collision_person", "CR_person"),
    "lost": ("lost", "lost"),
}


def _mean(records: list[dict], key: str) -> float:
    vals = [r[key] for r in records if key in r]
    return float(np.mean(vals)) if vals else float("nan")


def _fmt(x: float, pct: bool = True) -> str:
    return "-" if x != x else (f"{100 * x:.1f}" if pct else f"{x:.2f}")


def _subsets(records: list[dict], keep: dict[str, Callable[[dict], bool]]) -> dict[str, Any]:
    """Episodes, SR and OS of each named subset of the records."""
    out: dict[str, Any] = {}
    for name, test in keep.items():
        sub = [x for x in records if test(x)]
        out[name] = {"episodes": len(sub), "SR": _mean(sub, "success"), "OS": _mean(sub, "os")}
    return out


def _goal_split(records: list[dict]) -> dict[str, Any]:
    """SR of the episodes whose goal is in view from the start spot (``visible``) and the rest.

    Episodes whose goal cannot be seen from where they start (at any heading) need
    exploration; the split tells perception-and-approach failures from search failures.
    """
    return _subsets(
        records,
        {
            "visible": lambda x: x.get("goal_from_start") == 1.0,
            "hidden": lambda x: x.get("goal_from_start") == 0.0,
        },
    )


def _distance_split(records: list[dict]) -> dict[str, Any]:
    """SR of the episodes that start less than :data:`NEAR_START` from the goal, and the rest.

    Near episodes are within a few metres of the success radius: a policy that wanders and
    stops solves some of them (compare the uniform-random baseline's ``near`` SR).
    """
    return _subsets(
        records,
        {
            "near": lambda x: x.get("d_initial", np.inf) < NEAR_START,
            "far": lambda x: x.get("d_initial", -np.inf) >= NEAR_START,
        },
    )


# --- the families with tables of their own ---------------------------------------------------


def _vln_table(r: list[dict]) -> dict[str, Any]:
    out: dict[str, Any] = {
        "episodes": len(r),
        **{k.upper(): _mean(r, k) for k in ("ne", "os")},
        "SR": _mean(r, "success"),
        "SPL": _mean(r, "spl"),
        "nDTW": _mean(r, "ndtw"),
    }
    out["goal_from_start"] = _goal_split(r)
    out["start_distance"] = _distance_split(r)
    cells = defaultdict(list)
    for rec in r:
        cells[(rec["scene_type"], rec["episode_type"])].append(rec["success"])
    out["matrix"] = {f"{s}|{i}": [float(np.sum(v)), len(v)] for (s, i), v in cells.items()}
    return out


def _objectnav_table(r: list[dict]) -> dict[str, Any]:
    out: dict[str, Any] = {
        "episodes": len(r),
        "SR": _mean(r, "success"),
        "SPL": _mean(r, "spl"),
        "OS": _mean(r, "os"),
        "goal_from_start": _goal_split(r),
        "start_distance": _distance_split(r),
    }
    for split in ("seen", "synonym", "unseen"):
        sub = [x for x in r if x["episode_type"] == split]
        out[split] = {
            "episodes": len(sub),
            "SR": _mean(sub, "success"),
            "SPL": _mean(sub, "spl"),
            "OS": _mean(sub, "os"),
        }
    return out


def _tracking_means(r: list[dict]) -> dict[str, Any]:
    return {
        "episodes": len(r),
        "SR": _mean(r, "success"),
        "TR": _mean(r, "tr"),
        "CR": _mean(r, "cr"),
        "CR_person": _mean(r, "collision_person"),
        "lost": _mean(r, "lost"),
    }


def _tracking_table(r: list[dict]) -> dict[str, Any]:
    out = _tracking_means(r)
    for variant in ("stt", "dt"):
        out[variant.upper()] = _tracking_means([x for x in r if x["episode_type"] == variant])
    return out


def _goal_lines(name: str, table: dict[str, Any]) -> list[str]:
    """Markdown rows of a VLN / ObjectNav table's goal-from-start and start-distance splits."""
    lines: list[str] = []
    for key, header, labels in (
        (
            "goal_from_start",
            "goal from the start spot",
            (("visible", "in view at some heading"), ("hidden", "not in view")),
        ),
        (
            "start_distance",
            "start-to-goal distance",
            (("near", f"< {NEAR_START:g} m"), ("far", f">= {NEAR_START:g} m")),
        ),
    ):
        split = table[key]
        lines += [f"| {name}: {header} | SR | OS | episodes |", "|---|---|---|---|"]
        for k, label in labels:
            u = split[k]
            lines.append(f"| {label} | {_fmt(u['SR'])} | {_fmt(u['OS'])} | {u['episodes']} |")
        lines.append("")
    return lines


def _vln_lines(f: Family, t: dict[str, Any]) -> list[str]:
    return [
        f"| {f.label} | NE (m) | OS | SR | SPL | nDTW |",
        "|---|---|---|---|---|---|",
        f"| {t['episodes']} ep | {_fmt(t['NE'], False)} | {_fmt(t['OS'])} | "
        f"{_fmt(t['SR'])} | {_fmt(t['SPL'])} | {_fmt(t['nDTW'])} |",
        "",
        *_goal_lines(f.label, t),
    ]


def _objectnav_lines(f: Family, t: dict[str, Any]) -> list[str]:
    lines = [f"| {f.label} | SR | SPL | OS | episodes |", "|---|---|---|---|---|"]
    for split, u in [*((k, t[k]) for k in ("seen", "synonym", "unseen")), ("all", t)]:
        cells = " | ".join(_fmt(u[k]) for k in ("SR", "SPL", "OS"))
        lines.append(f"| {split} | {cells} | {u['episodes']} |")
    return [*lines, "", *_goal_lines(f.label, t)]


def _tracking_lines(f: Family, t: dict[str, Any]) -> list[str]:
    lines = [
        f"| {f.label} | SR | TR | CR | CR (person) | lost | episodes |",
        "|---|---|---|---|---|---|---|",
    ]
    for v in ("STT", "DT"):
        u = t[v]
        cells = " | ".join(_fmt(u[k]) for k in ("SR", "TR", "CR", "CR_person", "lost"))
        lines.append(f"| {v} | {cells} | {u['episodes']} |")
    return [*lines, ""]


# --- any other family --------------------------------------------------------------------------


def _generic_table(f: Family, r: list[dict]) -> dict[str, Any]:
    """Episodes, SR, the mean terminal reward and each metric of the family's entry."""
    out: dict[str, Any] = {"episodes": len(r), "SR": _mean(r, "success")}
    out["reward"] = _mean(r, "reward")
    for m in f.metrics:
        record_key, table_key = METRIC_KEYS.get(m, (m, m))
        out[table_key] = _mean(r, record_key)
    return out


def _generic_lines(f: Family, t: dict[str, Any]) -> list[str]:
    metrics = [m for m in f.metrics if m != "SR"]
    cols = ["SR", "reward", *metrics, "episodes"]
    cells = [_fmt(t["SR"]), _fmt(t["reward"], False)]
    for m in metrics:
        cells.append(_fmt(t[METRIC_KEYS.get(m, (m, m))[1]], m in LEGEND and m != "NE"))
    return [
        f"| {f.label} | {' | '.join(cols)} |",
        "|---|" + "---|" * len(cols),
        f"| all | {' | '.join(cells)} | {t['episodes']} |",
        "",
    ]


class Special(NamedTuple):
    """A family's own table code: records -> table, and the table's markdown lines."""

    table: Callable[[list[dict]], dict[str, Any]]
    lines: Callable[[Family, dict[str, Any]], list[str]]


SPECIAL = {  # family name -> its own table; a family not here gets the generic one
    "vln": Special(_vln_table, _vln_lines),
    "objectnav": Special(_objectnav_table, _objectnav_lines),
    "tracking": Special(_tracking_table, _tracking_lines),
}


def _families() -> list[Family]:
    """The registry's families, read at call time (a test may swap the registry)."""
    return [get_family(name) for name in family_names()]


def evaluate(records_by_task: dict[str, list[dict]]) -> dict[str, Any]:
    """Tables from per-episode records (see :func:`learner.eval.evaluate.run_episodes`).

    Raises:
        ValueError: A family that is not in the registry (the known ones named).
    """
    for name in records_by_task:
        get_family(name)
    out: dict[str, Any] = {}
    for f in _families():
        if f.name in records_by_task:
            r = records_by_task[f.name]
            own = SPECIAL.get(f.name)
            out[f.name] = own.table(r) if own is not None else _generic_table(f, r)
    out["mean_SR"] = float(np.mean([out[t]["SR"] for t in records_by_task]))
    return out


# One line per metric of the tables: what it measures and in what unit. Every value is a
# mean over the row's episodes; all but NE are percentages of episodes (or of steps: TR).
LEGEND = {
    "NE": "navigation error: geodesic distance (m) from where the episode ended to the goal; "
    "lower is better",
    "OS": "oracle success: % of episodes whose path came within the success radius of the goal "
    "at some step, stopped there or not",
    "SR": "success rate: % of episodes that succeeded (VLN, ObjectNav: stopped within the "
    "success radius, rewards.vln / rewards.obj.success_radius; tracking: ended behind the "
    "target within rewards.evt's success distances, 1-3 m by default, facing it, with no "
    "collision and the target not lost)",
    "SPL": "success weighted by path length: mean of success x l / max(p, l), l the shortest "
    "path's length and p the path taken's, in %",
    "nDTW": "normalised dynamic time warping: exp(-DTW / (|R| x 3 m)), how closely the path "
    "taken follows the instruction's reference path R, in % (100: the same points)",
    "TR": "tracking rate: % of an episode's decision steps with the target in view and within "
    "the success distance band, averaged over episodes",
    "CR": "collision rate: % of episodes that ended in a collision (with anything)",
    "CR (person)": "% of episodes that ended in a collision with a person",
    "lost": "% of episodes that ended because the target was lost (out of view and far)",
}
# What the generic table adds (the families of SPECIAL do not show it).
REWARD_LEGEND = "mean terminal reward of the episodes (the family's rewards section)"


def legend(tables: dict[str, Any]) -> list[str]:
    """Markdown lines explaining each metric the tables of ``tables`` show, once each."""
    shown = [f for f in _families() if f.name in tables]
    names = [m for f in shown for m in ("SR", *f.metrics)]
    order = [m for m in LEGEND if m in names]
    lines = [f"- **{m}**: {LEGEND[m]}" for m in order]
    if any(f.name not in SPECIAL for f in shown):
        lines.append(f"- **reward**: {REWARD_LEGEND}")
    return ["Metrics (means over the row's episodes):", "", *lines]


def markdown(tables: dict[str, Any], title: str = "") -> str:
    """The tables as markdown, with a legend of their metrics after them."""
    lines = [f"## {title}".rstrip(), ""]
    for f in _families():
        if f.name in tables:
            own = SPECIAL.get(f.name)
            lines += (own.lines if own is not None else _generic_lines)(f, tables[f.name])
    lines += [f"Mean SR over task families: {_fmt(tables['mean_SR'])}%", "", *legend(tables)]
    return "\n".join(lines) + "\n"


def heatmap(matrix: dict[str, list[float]], path: Path, title: str = "") -> None:
    """Scene type x instruction type success matrix with ``SR% (k/n)`` in every cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sr = np.full((len(SCENE_ORDER), len(INSTR_ORDER)), np.nan)
    text = [["-"] * len(INSTR_ORDER) for _ in SCENE_ORDER]
    for key, (k, n) in matrix.items():
        s, i = key.split("|")
        if s in SCENE_ORDER and i in INSTR_ORDER and n:
            r, c = SCENE_ORDER.index(s), INSTR_ORDER.index(i)
            sr[r, c] = k / n
            text[r][c] = f"{100 * k / n:.0f}%\n({int(k)}/{int(n)})"
    fig, ax = plt.subplots(figsize=(7, 4.5))
    im = ax.imshow(sr, cmap="coolwarm_r", vmin=0, vmax=1)
    ax.set_xticks(range(len(INSTR_ORDER)), INSTR_ORDER)
    ax.set_yticks(range(len(SCENE_ORDER)), SCENE_ORDER)
    for r in range(len(SCENE_ORDER)):
        for c in range(len(INSTR_ORDER)):
            ax.text(c, r, text[r][c], ha="center", va="center", fontsize=8)
    fig.colorbar(im, ax=ax, label="SR")
    ax.set_title(title or "VLN success: scene type x instruction type")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def clustered_lines(clustered: dict[str, Any]) -> list[str]:
    """Markdown of :func:`summary`: SR and reward ± scene-clustered SE per family and overall."""
    lines = [
        "SR (%) and mean terminal reward, ± SE clustered by scene (rows: episodes x samples):",
        "",
        "| family | rows | episodes | samples | scenes | SR | reward |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, t in clustered.items():
        label = get_family(name).label if name in family_names() else name
        sr, rw = t["SR"], t["reward"]
        lines.append(
            f"| {label} | {t['rows']} | {t['episodes']} | {t['samples']} | {t['scenes']} | "
            f"{_fmt(sr['mean'])} ± {_fmt(sr['se'])} | "
            f"{_fmt(rw['mean'], False)} ± {_fmt(rw['se'], False)} |"
        )
    return [*lines, ""]


def _clusterable(records: dict[str, list[dict]]) -> bool:
    keys = ("seed", "scene_id", "success", "reward")
    rows = [r for rs in records.values() for r in rs]
    return bool(rows) and all(k in r for r in rows for k in keys)


def write_report(
    tables: dict[str, Any],
    records: dict[str, list[dict]],
    out_dir: str | Path,
    title: str = "",
    settings: dict[str, Any] | None = None,
) -> dict[str, Path]:
    """Write ``eval.md``, ``eval.json`` and, with VLN, ``vln_matrix.png``.

    ``eval.json`` holds ``tables``, ``records`` (family -> rows, one per episode and sample:
    ``seed``, ``sample``, ``scene_id``, ``success``, ``reward``, ``steps``, ...), ``clustered``
    (:func:`summary`: SR and reward with scene-clustered SEs, when the rows carry scenes) and
    ``settings`` (how the rows were made: decoding, samples, seed, temperature, camera).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out / "eval.md", "json": out / "eval.json"}
    clustered = summary(records) if _clusterable(records) else None
    text = markdown(tables, title)
    if clustered is not None:
        text += "\n" + "\n".join(clustered_lines(clustered))
    if settings:
        text += "\nSettings: " + ", ".join(f"{k} {v}" for k, v in settings.items()) + "\n"
    paths["markdown"].write_text(text)
    report = {"tables": tables, "records": records, "clustered": clustered}
    report["settings"] = settings or {}
    paths["json"].write_text(json.dumps(report, indent=2))
    if "vln" in tables:  # VLN's own figure
        paths["heatmap"] = out / "vln_matrix.png"
        heatmap(tables["vln"]["matrix"], paths["heatmap"], title)
    return paths
