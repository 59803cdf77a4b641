"""``navrl bench sim``: decisions/s of one resident-scene simulator per task, on one core.

Each task runs oracle-driven episodes in one resident scene per scene type (pinned to one
CPU core, llvmpipe with one thread). Reported per task: decisions/s of the simulator (physics,
follower, rendering and task logic; the oracle's own planning is timed apart, as a policy
would replace it), the split of that time, and the one-off scene build time.

``startup`` reports a simulator worker's start-up, measured in a fresh process: the wall time
to import what ``navrl sim-worker`` imports (the console script's module, named by the
tree's ``pyproject.toml``, and ``sim_worker.worker``) and then to build its resident scene,
the RSS (``VmRSS``, peak ``VmHWM`` from ``/proc/self/status``) after each, and whether torch
was loaded. It runs twice and reports the second run (the first warms the byte-code and
page caches). With ``compare_tree`` (or ``$NAVRL_BENCH_COMPARE_TREE``: another checkout of
navrl, e.g. a worktree of an older commit) the same measurement runs on that tree
(``PYTHONPATH`` and working directory set to it, its own module names) in the same run,
reported beside this tree's as ``startup_compare``.

Offers:
    run, worker_startup.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from rl_service.families import family_names

__all__ = ["run", "worker_startup"]

COMPARE_ENV = "NAVRL_BENCH_COMPARE_TREE"
TREE = Path(__file__).resolve().parents[3]  # the source tree this module is in
# Runs in the measured process (no navrl import before the timer starts).
_STARTUP = """
import json, sys, time, tomllib
t0 = time.perf_counter()

def rss():
    fields = dict(line.split(":", 1) for line in open("/proc/self/status"))
    kb = lambda k: int(fields[k].split()[0]) / 1024 if k in fields else float("nan")
    return {"rss_mb": kb("VmRSS"), "hwm_mb": kb("VmHWM")}

script = tomllib.load(open("pyproject.toml", "rb"))["project"]["scripts"]["navrl"]
cli = script.split(":")[0]
__import__(cli)
import sim_worker.worker as worker
from rl_service.config import load_config
t1 = time.perf_counter()
after_imports = rss()
torch = "torch" in sys.modules
cfg = load_config(None)
sim = worker.simulator_factory(cfg)()
sim.load_scene(sys.argv[1])
t2 = time.perf_counter()
print(json.dumps({
    "cli_module": cli, "rl_service": __import__("rl_service").__file__,
    "import_s": t1 - t0, "scene_s": t2 - t1, "after_imports": after_imports,
    "after_scene": rss(), "torch_after_imports": torch, "torch": "torch" in sys.modules,
}))
"""


def worker_startup(tree: str | Path = TREE, scene_id: str = "apartment-train-0000") -> dict:
    """A fresh simulator worker's start-up in source tree ``tree`` (see the module docstring).

    Returns:
        ``import_s``, ``scene_s`` (s, inside the process), ``process_s`` (s, the whole process
        from the outside, interpreter start and exit included), ``after_imports`` and
        ``after_scene`` (``rss_mb``, ``hwm_mb``), ``torch_after_imports``, ``torch``, the
        tree and the module names measured.

    Raises:
        RuntimeError: The measured process failed (its stderr's last lines).
    """
    tree = Path(tree).resolve()
    env = {**os.environ, "PYTHONPATH": str(tree)}
    for _ in range(2):  # the first run warms the byte-code and page caches; the second counts
        t0 = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-c", _STARTUP, scene_id],
            cwd=tree,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        wall = time.perf_counter() - t0
        if done.returncode != 0:
            break
    if done.returncode != 0:
        tail = "\n".join(done.stderr.strip().splitlines()[-5:])
        raise RuntimeError(f"worker start-up in {tree}: exit {done.returncode}: {tail}")
    out = json.loads(done.stdout.strip().splitlines()[-1])
    return {"tree": str(tree), "scene_id": scene_id, "process_s": wall, **out}


def run(
    episodes_per_scene: int = 4,
    tasks: tuple[str, ...] = family_names(),
    single_core: bool = True,
    compare_tree: str | Path | None = None,
) -> dict[str, Any]:
    """Benchmark the simulator; see the module docstring.

    Args:
        episodes_per_scene: Oracle episodes per scene type and task.
        tasks: The task families timed.
        single_core: Pin this process (and the start-up's) to one CPU core.
        compare_tree: Another source tree whose worker start-up is measured too (default
            ``$NAVRL_BENCH_COMPARE_TREE``; unset: none).
    """
    if single_core and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        os.environ.setdefault("LP_NUM_THREADS", "1")
    import numpy as np

    from sim_worker.env import NavEnv
    from sim_worker.scenes import SCENE_TYPES

    report: dict[str, Any] = {"bench": "sim", "single_core": single_core, "tasks": {}}
    compare_tree = compare_tree or os.environ.get(COMPARE_ENV) or None
    report["startup"] = worker_startup()
    if compare_tree:
        report["startup_compare"] = worker_startup(compare_tree)
    for task in tasks:
        env = NavEnv(task=task, split="val_unseen", oracle_labels=False)
        oracle_s = step_s = 0.0
        parts = {"physics": 0.0, "follower": 0.0, "render": 0.0}
        decisions = 0
        builds = []
        for i, stype in enumerate(SCENE_TYPES):
            scene = f"{stype}-val_unseen-{i:04d}"
            for ep in range(episodes_per_scene):
                t0 = time.perf_counter()
                env.reset(seed=ep, options={"scene_id": scene})
                if ep == 0:
                    builds.append(time.perf_counter() - t0)
                while True:
                    t0 = time.perf_counter()
                    chunk, _ = env.task.oracle()
                    before = {k: getattr(env.sim.timings, k) for k in parts}
                    t1 = time.perf_counter()
                    _, _, term, trunc, _ = env.step(
                        {"waypoints": chunk.waypoints, "stop": int(chunk.stop)}
                    )
                    t2 = time.perf_counter()
                    for k in parts:
                        parts[k] += getattr(env.sim.timings, k) - before[k]
                    oracle_s += t1 - t0
                    step_s += t2 - t1
                    decisions += 1
                    if term or trunc:
                        break
        t = env.sim.timings
        task_s = step_s - sum(parts.values())
        report["tasks"][task] = {
            "decisions": decisions,
            "decisions_per_s": decisions / step_s,
            "ms_per_decision": 1e3 * step_s / decisions,
            "split_ms": {
                "physics": 1e3 * parts["physics"] / decisions,
                "follower": 1e3 * parts["follower"] / decisions,
                "render": 1e3 * parts["render"] / decisions,
                "task_logic": 1e3 * task_s / decisions,
            },
            "oracle_ms_per_decision": 1e3 * oracle_s / decisions,
            "scene_build_s_mean": float(np.mean(builds)),
            "scene_loads": t.scene_loads,
            "resolution": [env.sim.width, env.sim.height],
        }
        env.close()
    return report
