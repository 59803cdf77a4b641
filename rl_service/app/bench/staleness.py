"""The arms of ``navrl bench learn --max-staleness`` side by side, per eta.

Offers:
    staleness_table.
"""

from __future__ import annotations

from typing import Any

__all__ = ["staleness_table"]


def staleness_table(arms: dict[str, dict], etas: tuple[int, ...]) -> dict[str, Any]:
    """Per eta: the GRPO arm's training time to the target, final successes, busy fractions.

    ``time_to_target_vs_first`` is the GRPO arm's training time (s) to the running success
    of the bench's target over that of the first eta (the issue's target: at most 0.75 for
    eta 1 or 2), ``final_sr_minus_first`` its final success minus the first eta's (within
    0.02); the placebo's final success should stay near chance at every eta.
    """
    out: dict[str, Any] = {}
    base = arms.get(f"grpo-eta{etas[0]}")
    for k in etas:
        g, p = arms.get(f"grpo-eta{k}"), arms.get(f"placebo-eta{k}")
        row: dict[str, Any] = {}
        if g is not None:
            reached = g["reached_target"]
            row.update(
                grpo_time_to_target_s=reached["train_s"] if reached else None,
                grpo_iteration_at_target=reached["iteration"] if reached else None,
                grpo_final_sr=g["final_sr"],
                grpo_final_sr_se=g["final_sr_se"],
                grpo_train_s=g["train_s"],
                grpo_iterations=g["iterations"],
                grpo_learner_busy=g.get("learner_busy_fraction_mean"),
                grpo_fleet_busy=g.get("fleet_busy_fraction_mean"),
                grpo_staleness_mean=g.get("staleness_mean_mean"),
            )
            b = base["reached_target"] if base else None
            if reached and b:
                row["time_to_target_vs_first"] = reached["train_s"] / b["train_s"]
            if base and g["final_sr"] is not None and base["final_sr"] is not None:
                row["final_sr_minus_first"] = g["final_sr"] - base["final_sr"]
        if p is not None:
            row.update(placebo_final_sr=p["final_sr"], placebo_final_sr_se=p["final_sr_se"])
        out[f"eta{k}"] = row
    return out
