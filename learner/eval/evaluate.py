"""Evaluation harness: run a policy in the simulator and tabulate the paper's metrics.

Tables per task family: VLN (NE, OS, SR, SPL, nDTW), ObjectNav (SR, SPL per seen / synonym /
unseen vocabulary), Tracking (SR, TR, CR for STT and DT, with the share of episodes that ended
on contact with a person and on losing the target), as markdown and JSON. VLN and ObjectNav
also split SR by whether the goal can be seen from the episode's start spot at some heading
(``visible``) or not (``hidden``: finding it needs exploration), and by the geodesic
start-to-goal distance (``near``: under 5 m, a few metres from the success radius). Plus the
scene-type x instruction-type success matrix of VLN as a PNG heatmap with counts in every
cell (the paper's INSIGHT-Bench figure). Episodes are seeds ``0..n-1`` of the split's scene
rotation, so every policy meets the same episodes.

Envs are made from their Gymnasium ids (``sim_worker:navrl/VLN-v0`` ...), so the learner
depends on no simulator module.

Offers:
    ENV_IDS, run_episodes, run_agent, run_parallel (one process per family) with eval_spec,
    run_families (either), evaluate, write_report, heatmap; markdown with the LEGEND of its
    metrics.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from rl_service.interfaces import EpisodeSamplingError
from rl_service.runtime.child import FunctionSpec
from rl_service.runtime.progress import report_progress

__all__ = [
    "ENV_IDS",
    "eval_spec",
    "evaluate",
    "heatmap",
    "run_episodes",
    "run_families",
    "run_parallel",
    "write_report",
]

ENV_IDS = {
    "vln": "sim_worker:navrl/VLN-v0",
    "objectnav": "sim_worker:navrl/ObjectNav-v0",
    "tracking": "sim_worker:navrl/Tracking-v0",
}
SCENE_ORDER = ("apartment", "house", "commercial", "institution", "outdoor")
INSTR_ORDER = ("base", "direction", "relation", "extremum", "ordinal")
NEAR_START = 5.0  # m: start-to-goal distance under which an episode is "near" (R2R: >= 5 m)


def run_episodes(
    task: str,
    act: Callable[[dict, dict], dict],
    begin: Callable[[dict], None],
    cfg,
    split: str = "val_unseen",
    episodes: int = 50,
    num_scenes: int = 25,
    seed_offset: int = 0,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run ``episodes`` episodes of one task; returns one record per episode.

    Args:
        task: ``vln``, ``objectnav`` or ``tracking``.
        act: ``act(obs, info) -> action`` for the env.
        begin: Called with the first observation of each episode (agents reset there).
        cfg: Config passed to the env.
        split: Scene split.
        episodes: Episodes (seeds ``seed_offset .. seed_offset + episodes - 1``); a seed that
            makes no valid episode in its scene is skipped (named on stderr), so fewer
            records may come back.
        num_scenes: Scenes in the rotation.
        seed_offset: First seed.
        progress: Progress line on stderr.
    """
    env = gym.make(
        ENV_IDS[task], split=split, num_scenes=num_scenes, config=cfg, randomize_camera=False
    ).unwrapped
    records, skipped = [], []
    report_progress(task, 0, episodes, "episodes")  # to a parent run_per_task, if any
    for k in range(episodes):
        try:
            obs, info = env.reset(seed=seed_offset + k)
        except EpisodeSamplingError as exc:  # the same seeds for every agent: comparable
            skipped.append(f"seed {seed_offset + k} ({exc})")
            report_progress(task, k + 1, episodes, "episodes", f"{len(skipped)} skipped")
            continue
        begin(obs)
        meta = {
            "scene_type": info["scene_type"],
            "episode_type": info["episode_type"],
            "scene_id": info["scene_id"],
            "seed": seed_offset + k,
        }
        while True:
            obs, _, term, trunc, info = env.step(act(obs, info))
            if term or trunc:
                break
        records.append({**meta, **info["metrics"], "reward": info["reward_terms"]["reward_total"]})
        sr = np.mean([r["success"] for r in records])
        report_progress(task, k + 1, episodes, "episodes", f"SR {sr:.3f}")
        if progress:
            print(f"\r{task} {k + 1}/{episodes} SR {sr:.3f}", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    if skipped:
        print(f"{task}: skipped unsampleable {', '.join(skipped)}", file=sys.stderr)
    env.close()
    return records


def run_agent(
    agent,
    cfg,
    tasks=("vln", "objectnav", "tracking"),
    split: str = "val_unseen",
    episodes: int = 50,
    num_scenes: int = 25,
    progress: bool = True,
) -> dict[str, list[dict[str, Any]]]:
    """:func:`run_episodes` of an agent on each task, by task.

    The agent is a :class:`~learner.eval.agent.PolicyAgent` or
    :class:`~learner.eval.agent.RandomAgent`:
    ``reset(instruction)`` at each episode start, ``act(obs) -> (action, ids)`` per decision.
    """
    return {
        t: run_episodes(
            t,
            lambda obs, info: agent.act(obs)[0],
            lambda obs: agent.reset(obs["instruction"]),
            cfg,
            split,
            episodes,
            num_scenes,
            progress=progress,
        )
        for t in tasks
    }


def eval_spec(
    tokenizer: str | Path,
    checkpoint: str | Path | None = None,
    split: str = "val_unseen",
    episodes: int = 50,
    scenes: int = 25,
    sample: bool = False,
    seed: int = 0,
) -> Callable[[str, Path, Path], FunctionSpec]:
    """The ``spec_of`` of :func:`run_parallel`: one family's :func:`learner.entrypoints.eval_part`.

    ``checkpoint`` None evaluates the uniform-random token baseline.
    """

    def spec_of(task: str, config: Path, out: Path) -> FunctionSpec:
        kwargs = {"config": str(config), "task": task, "out": str(out)}
        kwargs |= {"tokenizer": str(tokenizer), "split": split, "episodes": episodes}
        kwargs |= {"checkpoint": None if checkpoint is None else str(checkpoint)}
        random = checkpoint is None  # the baseline: argmax of nothing, seed 0 (as --random)
        kwargs |= {"scenes": scenes, "sample": sample and not random, "seed": 0 if random else seed}
        return FunctionSpec("learner.entrypoints.eval_part", kwargs)

    return spec_of


def run_parallel(
    cfg,
    out: str | Path,
    tasks,
    spec_of: Callable[[str, Path, Path], FunctionSpec],
    workers: int,
    progress: bool = True,
    status_every_s: float | None = 10.0,
) -> dict[str, list[dict[str, Any]]]:
    """The records of each task family from its own process (:func:`eval_spec`).

    The families are independent (their own envs and seeds), so they run side by side, at
    most ``workers`` at a time with the cores shared between them
    (:func:`rl_service.runtime.parallel.run_per_task`); the records are those a single process
    gives. Each process writes its report into a part folder under ``out``, removed once read.

    Args:
        cfg: The resolved config (handed to every process).
        out: The report folder.
        tasks: Task families.
        spec_of: ``spec_of(task, config_path, part_folder)``: what the process of one
            family runs (:func:`eval_spec`).
        workers: Processes at once.
        progress: Each family's progress (:class:`rl_service.runtime.progress.ProgressBoard`).
        status_every_s: Not on a terminal: at most this often, a line per family whose
            progress changed (episodes done, rate, ETA, SR so far); None: start and finish
            only.

    Raises:
        rl_service.runtime.parallel.WorkerFailed: A family's process failed (named, with its
            stderr).
    """
    import shutil

    from rl_service.runtime.parallel import run_per_task

    out = Path(out)
    part = {t: out / f".part-{t}" for t in tasks}
    run_per_task(
        cfg, out, tasks, lambda t, config: spec_of(t, config, part[t]), workers, "eval",
        progress, status_every_s,
    )  # fmt: skip
    records = {}
    for t in tasks:
        records[t] = json.loads((part[t] / "eval.json").read_text())["records"][t]
        shutil.rmtree(part[t])
    return records


def run_families(
    make_agent: Callable[[], Any],
    cfg,
    tokenizer: str | Path,
    checkpoint: str | Path | None,
    out: str | Path,
    workers: int = 1,
    tasks=("vln", "objectnav", "tracking"),
    split: str = "val_unseen",
    episodes: int = 50,
    num_scenes: int = 25,
    sample: bool = False,
    seed: int = 0,
) -> dict[str, list[dict[str, Any]]]:
    """The records of ``navrl eval``, in this process or one process per family.

    :func:`run_agent` here, or with ``workers > 1`` and several families
    :func:`run_parallel` (the same records). ``make_agent()`` builds the in-process agent of
    ``checkpoint`` at ``tokenizer`` (None: the random baseline), only when it runs here; the
    processes load the same files with the same ``sample`` and ``seed``.
    """
    if workers > 1 and len(tasks) > 1:
        spec_of = eval_spec(tokenizer, checkpoint, split, episodes, num_scenes, sample, seed)
        return run_parallel(cfg, out, tasks, spec_of, workers)
    return run_agent(make_agent(), cfg, tasks, split, episodes, num_scenes)


def _mean(records: list[dict], key: str) -> float:
    vals = [r[key] for r in records if key in r]
    return float(np.mean(vals)) if vals else float("nan")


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


def evaluate(records_by_task: dict[str, list[dict]]) -> dict[str, Any]:
    """Tables from per-episode records (see :func:`run_episodes`)."""
    out: dict[str, Any] = {}
    if "vln" in records_by_task:
        r = records_by_task["vln"]
        out["vln"] = {
            "episodes": len(r),
            **{k.upper(): _mean(r, k) for k in ("ne", "os")},
            "SR": _mean(r, "success"),
            "SPL": _mean(r, "spl"),
            "nDTW": _mean(r, "ndtw"),
        }
        out["vln"]["goal_from_start"] = _goal_split(r)
        out["vln"]["start_distance"] = _distance_split(r)
        cells = defaultdict(list)
        for rec in r:
            cells[(rec["scene_type"], rec["episode_type"])].append(rec["success"])
        out["vln"]["matrix"] = {
            f"{s}|{i}": [float(np.sum(v)), len(v)] for (s, i), v in cells.items()
        }
    if "objectnav" in records_by_task:
        r = records_by_task["objectnav"]
        out["objectnav"] = {
            "episodes": len(r),
            "SR": _mean(r, "success"),
            "SPL": _mean(r, "spl"),
            "OS": _mean(r, "os"),
            "goal_from_start": _goal_split(r),
            "start_distance": _distance_split(r),
        }
        for split in ("seen", "synonym", "unseen"):
            sub = [x for x in r if x["episode_type"] == split]
            out["objectnav"][split] = {
                "episodes": len(sub),
                "SR": _mean(sub, "success"),
                "SPL": _mean(sub, "spl"),
                "OS": _mean(sub, "os"),
            }
    if "tracking" in records_by_task:
        r = records_by_task["tracking"]
        out["tracking"] = {
            "episodes": len(r),
            "SR": _mean(r, "success"),
            "TR": _mean(r, "tr"),
            "CR": _mean(r, "cr"),
            "CR_person": _mean(r, "collision_person"),
            "lost": _mean(r, "lost"),
        }
        for variant in ("stt", "dt"):
            sub = [x for x in r if x["episode_type"] == variant]
            out["tracking"][variant.upper()] = {
                "episodes": len(sub),
                "SR": _mean(sub, "success"),
                "TR": _mean(sub, "tr"),
                "CR": _mean(sub, "cr"),
                "CR_person": _mean(sub, "collision_person"),
                "lost": _mean(sub, "lost"),
            }
    out["mean_SR"] = float(np.mean([out[t]["SR"] for t in records_by_task]))
    return out


def _fmt(x: float, pct: bool = True) -> str:
    return "-" if x != x else (f"{100 * x:.1f}" if pct else f"{x:.2f}")


_TRACK_COLS = ("SR", "TR", "CR", "CR_person", "lost")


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
_LEGEND_OF = {
    "vln": ("NE", "OS", "SR", "SPL", "nDTW"),
    "objectnav": ("SR", "SPL", "OS"),
    "tracking": ("SR", "TR", "CR", "CR (person)", "lost"),
}


def legend(tables: dict[str, Any]) -> list[str]:
    """Markdown lines explaining each metric the tables of ``tables`` show, once each."""
    names = [m for task in _LEGEND_OF if task in tables for m in _LEGEND_OF[task]]
    order = [m for m in LEGEND if m in names]
    return ["Metrics (means over the row's episodes):", ""] + [
        f"- **{m}**: {LEGEND[m]}" for m in order
    ]


def markdown(tables: dict[str, Any], title: str = "") -> str:
    """The tables as markdown, with a legend of their metrics after them."""
    lines = [f"## {title}".rstrip(), ""]
    if "vln" in tables:
        t = tables["vln"]
        lines += [
            "| VLN | NE (m) | OS | SR | SPL | nDTW |",
            "|---|---|---|---|---|---|",
            f"| {t['episodes']} ep | {_fmt(t['NE'], False)} | {_fmt(t['OS'])} | "
            f"{_fmt(t['SR'])} | {_fmt(t['SPL'])} | {_fmt(t['nDTW'])} |",
            "",
            *_goal_lines("VLN", t),
        ]
    if "objectnav" in tables:
        t = tables["objectnav"]
        lines += ["| ObjectNav | SR | SPL | OS | episodes |", "|---|---|---|---|---|"]
        for split, u in [*((k, t[k]) for k in ("seen", "synonym", "unseen")), ("all", t)]:
            cells = " | ".join(_fmt(u[k]) for k in ("SR", "SPL", "OS"))
            lines.append(f"| {split} | {cells} | {u['episodes']} |")
        lines += ["", *_goal_lines("ObjectNav", t)]
    if "tracking" in tables:
        t = tables["tracking"]
        lines += [
            "| Tracking | SR | TR | CR | CR (person) | lost | episodes |",
            "|---|---|---|---|---|---|---|",
        ]
        for v in ("STT", "DT"):
            u = t[v]
            cells = " | ".join(_fmt(u[k]) for k in _TRACK_COLS)
            lines.append(f"| {v} | {cells} | {u['episodes']} |")
        lines.append("")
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


def write_report(
    tables: dict[str, Any], records: dict[str, list[dict]], out_dir: str | Path, title: str = ""
) -> dict[str, Path]:
    """Write ``eval.md``, ``eval.json`` (tables and records) and ``vln_matrix.png``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out / "eval.md", "json": out / "eval.json"}
    paths["markdown"].write_text(markdown(tables, title))
    paths["json"].write_text(json.dumps({"tables": tables, "records": records}, indent=2))
    if "vln" in tables:
        paths["heatmap"] = out / "vln_matrix.png"
        heatmap(tables["vln"]["matrix"], paths["heatmap"], title)
    return paths
