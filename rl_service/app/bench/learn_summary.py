"""One arm's ``metrics.jsonl`` rows of ``navrl bench learn`` as curves and a final success.

Offers:
    summary, read_rows, FINAL_WINDOW, TARGET_SR, PLACEBO_BAND.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["FINAL_WINDOW", "PLACEBO_BAND", "TARGET_SR", "read_rows", "summary"]

FINAL_WINDOW = 5  # iterations averaged for the final success and the target check
TARGET_SR = 0.9  # success the GRPO arm should reach
PLACEBO_BAND = 0.15  # the placebo's final success should stay this close to chance


def read_rows(path: Path) -> list[dict]:
    """The complete lines of a ``metrics.jsonl`` (a half-written last line is left out)."""
    if not path.is_file():
        return []
    text = path.read_text()
    return [json.loads(line) for line in text.split("\n")[:-1] if line.strip()]


def summary(rows: list[dict]) -> dict[str, Any]:
    """Per-iteration curves and the final success of one arm's ``metrics.jsonl`` rows.

    An iteration whose jobs all failed has no episodes: its success is None, and the final
    window and the target check take the last iterations that have episodes. The final
    success pools their episodes (successes / episodes); its standard error is binomial.
    ``<key>_mean`` are the means over the rows of the busy fractions, the staleness and the
    rollout and update seconds of an iteration (wall; at eta >= 1 they overlap, and
    ``rollout_s`` is the iteration's wall minus its update).
    """

    def value(row: dict, *keys: str) -> float | None:
        v = next((row[k] for k in keys if k in row), None)
        return float(v) if v is not None and np.isfinite(v) else None

    sr = [value(r, "sr/probe", "sr") for r in rows]
    episodes = [int(r.get("episodes", 0)) for r in rows]
    t = np.cumsum([r.get("rollout_s", 0.0) + r.get("update_s", 0.0) for r in rows])
    have = [k for k, x in enumerate(sr) if x is not None and episodes[k] > 0]
    last = have[-FINAL_WINDOW:]
    n = sum(episodes[k] for k in last)
    final = sum(sr[k] * episodes[k] for k in last) / n if n else None
    se = float(np.sqrt(final * (1 - final) / n)) if n else None
    reached = None
    for m in range(FINAL_WINDOW - 1, len(have)):  # windows of iterations that have episodes
        window = have[m - FINAL_WINDOW + 1 : m + 1]
        if np.mean([sr[k] for k in window]) >= TARGET_SR:
            k = have[m]  # the row at which the window that reached it ends
            reached = {"iteration": int(rows[k]["iteration"]), "train_s": float(t[k])}
            break
    return {
        "iterations": len(rows),
        "sr": sr,
        "reward_mean": [value(r, "reward_mean") for r in rows],
        "kl": [value(r, "kl") for r in rows],
        "episodes": episodes,
        "train_s_at_iteration": [float(x) for x in t],
        "final_sr": final,
        "final_sr_se": se,
        "final_episodes": n,
        "first_sr": sr[have[0]] if have else None,
        "reached_target": reached,
        "iterations_without_episodes": len(rows) - len(have),
        "job_failures": int(sum(r.get("job_failures", 0) for r in rows)),
        "dropped_jobs": int(sum(r.get("dropped_jobs", 0) for r in rows)),
        "stale_groups_discarded": int(sum(r.get("stale_groups_discarded", 0) for r in rows)),
        **{
            f"{k}_mean": float(np.mean([r[k] for r in rows if k in r]))
            for k in (
                "learner_busy_fraction",
                "fleet_busy_fraction",
                "staleness_mean",
                "rollout_s",
                "update_s",
            )
            if any(k in r for r in rows)
        },  # fmt: skip
    }
