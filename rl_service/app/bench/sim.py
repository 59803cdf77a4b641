"""``navrl bench sim``: decisions/s of one resident-scene simulator per task, on one core.

Each task runs oracle-driven episodes in one resident scene per scene type (pinned to one
CPU core, llvmpipe with one thread). Reported per task: decisions/s of the simulator (physics,
follower, rendering and task logic; the oracle's own planning is timed apart, as a policy
would replace it), the split of that time, and the one-off scene build time.
"""

from __future__ import annotations

import os
import time
from typing import Any

from rl_service.families import family_names


def run(
    episodes_per_scene: int = 4,
    tasks: tuple[str, ...] = family_names(),
    single_core: bool = True,
) -> dict[str, Any]:
    """Benchmark the simulator; see the module docstring."""
    if single_core and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        os.environ.setdefault("LP_NUM_THREADS", "1")
    import numpy as np

    from sim_worker.env import NavEnv
    from sim_worker.scenes import SCENE_TYPES

    report: dict[str, Any] = {"bench": "sim", "single_core": single_core, "tasks": {}}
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
