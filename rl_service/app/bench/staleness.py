"""The arms of ``navrl bench learn --max-staleness`` side by side, per eta (and per seed).

An arm's name says what it runs: ``<grpo|placebo>[-eta<k>][-s<seed>]``, ``learner.grpo.
placebo`` by its kind, ``learner.max_staleness=k`` and ``learner.seed=seed`` when named
(:func:`arm_settings`). With ``--seeds N`` (:func:`arm_names`) every training seed runs
every eta, the seeds one after the other and the etas of seed ``s`` in the order rotated by
``s`` (seed 0: 0, 1, 2; seed 1: 1, 2, 0; seed 2: 2, 0, 1), so a drift of the machine's load
during the run falls on every eta alike; each eta's GRPO arm is followed by its placebo.
:func:`seeds_table` then compares the etas over the seeds, paired by seed.

Offers:
    arm_names, arm_settings, staleness_table, seeds_table.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from rl_service.app.bench.learn_summary import PLACEBO_BAND

__all__ = ["arm_names", "arm_settings", "seeds_table", "staleness_table"]

_NAME = re.compile(r"(grpo|placebo)(?:-eta(\d+))?(?:-s(\d+))?")


def arm_names(
    kinds: tuple[str, ...],
    etas: tuple[int, ...] | None,
    seeds: int | None = None,
    placebo_seeds: int | None = None,
) -> tuple[str, ...]:
    """The arms to run, in order: ``kinds`` (``grpo``, ``placebo``) per eta (per seed).

    Without ``seeds``: per eta in the given order (``grpo-eta0``, ``placebo-eta0``, ...).
    With ``seeds`` N: seed 0's etas, then seed 1's rotated by one, ... (module docstring);
    ``etas`` None is a single unnamed eta (the config's). ``placebo_seeds`` K: the placebo
    arms of the first K seeds only (default: every seed's).

    Raises:
        ValueError: ``seeds`` below 1, ``placebo_seeds`` outside 0..seeds, or an eta given
            twice.
    """
    if seeds is not None and seeds < 1:
        raise ValueError(f"--seeds: at least 1 training seed, got {seeds}")
    k = seeds if placebo_seeds is None else placebo_seeds
    if seeds is not None and not 0 <= k <= seeds:
        raise ValueError(f"--placebo-seeds: expected 0..{seeds} (--seeds), got {k}")
    if etas is not None and len(set(etas)) != len(etas):
        raise ValueError(f"--max-staleness: each value once, got {','.join(map(str, etas))}")
    tags = [f"-eta{k}" for k in etas] if etas else [""]
    if seeds is None:
        return tuple(f"{a}{t}" for t in tags for a in kinds)
    out = []
    for s in range(seeds):
        r = s % len(tags)
        mine = [a for a in kinds if s < k or a != "placebo"]
        out += [f"{a}{t}-s{s}" for t in tags[r:] + tags[:r] for a in mine]
    return tuple(out)


def arm_settings(arm: str) -> list[str]:
    """The settings an arm's name stands for (module docstring).

    Raises:
        ValueError: A name not of the form ``<grpo|placebo>[-eta<k>][-s<seed>]``.
    """
    m = _NAME.fullmatch(arm)
    if m is None:
        raise ValueError(f"bench arm {arm!r}: expected <grpo|placebo>[-eta<k>][-s<seed>]")
    out = [f"learner.grpo.placebo={str(m[1] == 'placebo').lower()}"]
    if m[2] is not None:
        out.append(f"learner.max_staleness={m[2]}")
    if m[3] is not None:
        out.append(f"learner.seed={m[3]}")
    return out


def staleness_table(
    arms: dict[str, dict], etas: tuple[int, ...], suffix: str = ""
) -> dict[str, Any]:
    """Per eta: the GRPO arm's training time to the target, final successes, busy fractions.

    ``time_to_target_vs_first`` is the GRPO arm's training time (s) to the running success
    of the bench's target over that of the first eta (the issue's target: at most 0.75 for
    eta 1 or 2), ``final_sr_minus_first`` its final success minus the first eta's (within
    0.02); the placebo's final success should stay near chance at every eta. ``suffix``
    picks one seed's arms (``-s1``).
    """
    out: dict[str, Any] = {}
    base = arms.get(f"grpo-eta{etas[0]}{suffix}")
    for k in etas:
        g, p = arms.get(f"grpo-eta{k}{suffix}"), arms.get(f"placebo-eta{k}{suffix}")
        row: dict[str, Any] = {}
        if g is not None:
            reached = g["reached_target"]
            cpu = g.get("cpu") or {}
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
                grpo_rollout_s=g.get("rollout_s_mean"),
                grpo_update_s=g.get("update_s_mean"),
                grpo_stale_groups_discarded=g.get("stale_groups_discarded"),
                grpo_cores=cpu.get("cores"),
                grpo_cpu_s_per_iteration=cpu.get("cpu_s_per_iteration"),
                grpo_machine_busy_cores=cpu.get("machine_busy_cores"),
                grpo_other_busy_cores=cpu.get("other_busy_cores"),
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


def _mean_se(xs: list) -> dict[str, Any]:
    """Mean, standard error and count of ``xs``, its None left out.

    The standard error is the sd (ddof 1) over sqrt n; None for n < 2.
    """
    v = [float(x) for x in xs if x is not None]
    se = float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else None
    return {"mean": float(np.mean(v)) if v else None, "se": se, "n": len(v)}


def _group_means(rows: list[dict], key: str) -> dict[str, Any] | None:
    """Per group (``learner``, ``workers``, ...) the mean and SE over ``rows``' ``key`` dicts."""
    dicts = [r[key] for r in rows if r.get(key)]
    if not dicts:
        return None
    return {g: _mean_se([d.get(g) for d in dicts]) for g in sorted(set().union(*dicts))}


def seeds_table(arms: dict[str, dict], etas: tuple[int, ...], seeds: int) -> dict[str, Any]:
    """The etas compared over ``seeds`` training seeds, paired by seed.

    ``per_seed``: :func:`staleness_table` of each seed. Per eta: the mean and standard
    error over the seeds (``{"mean", "se", "n"}``; SE is the sd over seeds over sqrt n) of
    the GRPO arm's time to the target (seeds that reached it), final success, busy
    fractions, rollout and update seconds per iteration, cores used per process group and
    CPU seconds per iteration, the machine's busy cores; the placebo's final success; and,
    paired by seed against the first eta, the ratio of the times to the target (``time_to_
    target_vs_first``, over the seeds where both reached it) and the difference of final
    successes. ``time_to_target_ratio_of_means`` is the ratio of the mean times.
    ``placebo_within_band``: the placebo of every seed that ran one (``--placebo-seeds``)
    within :data:`PLACEBO_BAND` of chance (None without a placebo).
    """
    from sim_worker.probe_sim import CHANCE

    per_seed = {f"s{s}": staleness_table(arms, etas, f"-s{s}") for s in range(seeds)}
    out: dict[str, Any] = {"seeds": seeds, "per_seed": per_seed}
    base_t = _mean_se([per_seed[f"s{s}"][f"eta{etas[0]}"].get("grpo_time_to_target_s")
                       for s in range(seeds)])["mean"]  # fmt: skip
    for k in etas:
        rows = [per_seed[f"s{s}"][f"eta{k}"] for s in range(seeds)]
        col = {
            key: _mean_se([r.get(f"grpo_{key}") for r in rows])
            for key in (
                "time_to_target_s", "iteration_at_target", "final_sr", "train_s",
                "learner_busy", "fleet_busy", "staleness_mean", "rollout_s", "update_s",
                "stale_groups_discarded", "machine_busy_cores", "other_busy_cores",
            )
        }  # fmt: skip
        col["time_to_target_vs_first"] = _mean_se([r.get("time_to_target_vs_first") for r in rows])
        col["final_sr_minus_first"] = _mean_se([r.get("final_sr_minus_first") for r in rows])
        t = col["time_to_target_s"]["mean"]
        col["time_to_target_ratio_of_means"] = t / base_t if t and base_t else None
        col["cores"] = _group_means(rows, "grpo_cores")
        col["cpu_s_per_iteration"] = _group_means(rows, "grpo_cpu_s_per_iteration")
        placebo = [r["placebo_final_sr"] for r in rows if r.get("placebo_final_sr") is not None]
        col["placebo_final_sr"] = _mean_se(placebo)
        col["placebo_within_band"] = (
            all(abs(p - CHANCE) <= PLACEBO_BAND for p in placebo) if placebo else None
        )
        out[f"eta{k}"] = col
    return out
