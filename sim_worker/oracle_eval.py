"""Success of the oracle on its own tasks: proves the tasks solvable and the labels right.

``navrl oracle-eval --task T --split val_unseen --episodes 100`` runs the expert on episodes
spread over the split's scenes and prints SR (and the task's other metrics).
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from sim_worker.env import NavEnv
from sim_worker.metrics import aggregate


def evaluate_oracle(
    task: str,
    split: str = "val_unseen",
    episodes: int = 100,
    num_scenes: int = 25,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the oracle on ``episodes`` episodes (seeds 0..n-1 over ``num_scenes`` scenes)."""
    env = NavEnv(task=task, split=split, num_scenes=num_scenes)
    records = []
    for seed in range(episodes):
        env.reset(seed=seed)
        while True:
            chunk, _ = env.task.oracle()
            _, _, term, trunc, info = env.step(
                {"waypoints": chunk.waypoints, "stop": int(chunk.stop)}
            )
            if term or trunc:
                break
        records.append(info["metrics"])
        if progress:
            sr = np.mean([r["success"] for r in records])
            print(
                f"\r{task} {seed + 1}/{episodes} SR {sr:.3f}", end="", flush=True, file=sys.stderr
            )
    if progress:
        print(file=sys.stderr)
    env.close()
    return {
        "task": task,
        "split": split,
        "episodes": episodes,
        "num_scenes": num_scenes,
        "metrics": aggregate(records),
    }
