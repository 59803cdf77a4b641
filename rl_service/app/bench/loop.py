"""``navrl bench loop``: episodes trained per wall second, synchronous vs asynchronous GRPO.

The real learner loop over the real fleet, as in ``navrl bench learn`` (the probe task, a
router, ``fleet.num_sim_workers`` workers, an inference server and the learner, each its own
process on loopback), once per ``learner.max_staleness`` value (default 0 and 1), one after
the other in one run so each has the machine to itself. Per eta the report has the episodes
trained per second of the learner's loop (``groups_trained x G`` summed over the
iterations, over the summed iteration wall times), the mean busy fractions of the learner
(update time / wall) and of the fleet (time with jobs in flight / wall), the mean update and
rollout times, the staleness of the trained decisions, the CPU seconds and cores used by the
learner, the workers, the server and the router (:mod:`rl_service.app.bench.cpu`), and the
speed-up over the first eta.
Short by default (:data:`LOOP_ITERATIONS` iterations); ``--set learner.iterations=N`` runs
more.

Offers:
    run, LOOP_ITERATIONS.
"""

from __future__ import annotations

import os
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from rl_service.app.bench import learn
from rl_service.config import load_config

__all__ = ["LOOP_ITERATIONS", "run"]

LOOP_ITERATIONS = 25  # iterations per arm (the first, with the start-up, is left out)


def _arm_numbers(rows: list[dict], group_size: int) -> dict[str, Any]:
    """The loop's throughput and busy fractions from one arm's ``metrics.jsonl`` rows.

    The first iteration is left out: it holds the fleet's start (the first rollouts wait
    for the servers' first weights).
    """
    rows = rows[1:]
    wall = float(sum(r["rollout_s"] + r["update_s"] for r in rows))
    episodes = int(sum(r.get("groups_trained", 0) for r in rows)) * group_size

    def mean(key: str) -> float | None:
        xs = [r[key] for r in rows if key in r]
        return float(np.mean(xs)) if xs else None

    return {
        "iterations_timed": len(rows),
        "loop_s": wall,
        "episodes_trained": episodes,
        "episodes_trained_per_s": episodes / wall if wall > 0 else None,
        "learner_busy_fraction": mean("learner_busy_fraction"),
        "fleet_busy_fraction": mean("fleet_busy_fraction"),
        "update_s_mean": mean("update_s"),
        "iteration_s_mean": wall / len(rows) if rows else None,
        "staleness_mean": mean("staleness_mean"),
        "staleness_max": max((r.get("staleness_max", 0.0) for r in rows), default=None),
        "stale_groups_discarded": int(sum(r.get("stale_groups_discarded", 0) for r in rows)),
        "behaviour_weight_mean": mean("behaviour_weight_mean"),
        "behaviour_capped_fraction": mean("behaviour_capped_fraction"),
    }


def run(
    config_path: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    max_staleness: tuple[int, ...] = (0, 1),
    budget_s: float = 600.0,
    root: str | Path | None = None,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the loop once per eta; returns the report.

    Args:
        config_path: A YAML config; ``navrl bench learn``'s settings apply over it.
        overrides: ``KEY=VALUE`` settings over every arm (``--set``).
        max_staleness: The etas (``--max-staleness``), the first the one compared with.
        budget_s: Wall-clock budget of each arm's learner (s).
        root: Folder of the assets and run folders (default ``runs/bench/loop-<stamp>``).
        seed: Seed of the assets (tokenizer, policy, pool).
        progress: One line per iteration on stderr.
    """
    settings = [*learn.BENCH_SETTINGS, f"learner.iterations={LOOP_ITERATIONS}", *overrides]
    base = load_config(config_path, settings)
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    root = Path(root) if root is not None else Path("runs") / "bench" / f"loop-{stamp}"
    assets = learn._assets(base, root / "assets", seed)
    arms: dict[str, dict[str, Any]] = {}
    for k in max_staleness:
        name = f"grpo-eta{k}"
        paths = learn._arm_config(config_path, settings, root, name, base.learner.iterations)
        arm = learn._run_arm(*paths, assets, budget_s, name, progress)
        rows = learn._read_rows(Path(arm["run_dir"]) / "metrics.jsonl")
        arms[name] = {
            "max_staleness": k,
            "iterations": arm["iterations"],
            **_arm_numbers(rows, base.learner.grpo.group_size),
            "final_sr": arm["final_sr"],
            "clean_shutdown": arm["clean_shutdown"],
            "cpu": arm["cpu"],  # CPU seconds per process group (bench/cpu.py)
            "run_dir": arm["run_dir"],
        }
    first = arms[f"grpo-eta{max_staleness[0]}"]["episodes_trained_per_s"]
    for arm in arms.values():
        rate = arm["episodes_trained_per_s"]
        arm["speedup_vs_first"] = rate / first if rate and first else None
    return {
        "bench": "loop",
        "task": "probe",
        "arms": arms,
        "config": {
            "batch_seeds": base.learner.grpo.batch_seeds,
            "group_size": base.learner.grpo.group_size,
            "iterations": base.learner.iterations,
            "sim_workers": base.fleet.num_sim_workers,
            "infer_servers": base.fleet.num_infer_servers,
            "policy_preset": base.policy.preset,
            "settings": settings,
        },
        "root": str(root),
        "machine": {"cpus": os.cpu_count(), "load_avg_1m_at_end": os.getloadavg()[0]},
    }
