"""The balanced training index: task balance, the stop cap and the L0 cluster cap.

Paper "Navigation Data": stop samples are capped at 2% of the mixture and trajectory clusters
(the L0 code of the RVQ tokenizer) at a 5% share each.

Offers:
    cap_masses: the water-filling step on group masses.
    build_index: sampling weights over an :class:`learner.sft.data.ExpertDataset`.
"""

from __future__ import annotations

import warnings

import numpy as np

from learner.sft.data import ExpertDataset

__all__ = ["build_index", "cap_masses"]


def cap_masses(mass: np.ndarray, caps: np.ndarray) -> np.ndarray:
    """Cap group masses, keeping the uncapped groups' proportions (water-filling).

    A set ``C`` of capped groups gets exactly its caps; the others share ``1 - sum_C cap``
    in proportion to their masses. ``C`` starts empty and grows by every group whose share
    exceeds its cap until none does; capping a group only raises the others' shares, so no
    group ever leaves ``C`` and this is the fixed point of "scale the over-represented groups
    down and renormalise", reached in at most ``G`` rounds.

    Args:
        mass: ``[G]`` non-negative masses summing to 1.
        caps: ``[G]`` largest share of each group; ``sum(caps) >= 1`` (feasible).

    Returns:
        ``[G]`` capped masses, summing to 1.
    """
    mass, caps = np.asarray(mass, np.float64), np.asarray(caps, np.float64)
    capped = np.zeros(len(mass), dtype=bool)
    out = mass.copy()
    for _ in range(len(mass) + 1):
        free = ~capped & (mass > 0)
        rest = 1.0 - caps[capped].sum()
        out = np.where(capped, caps, 0.0)
        if free.any():
            out[free] = mass[free] * rest / mass[free].sum()
        over = free & (out > caps * (1 + 1e-9))
        if not over.any():
            break
        capped |= over
    return out


def build_index(
    ds: ExpertDataset,
    codes_l0: np.ndarray | None = None,
    stop_cap: float = 0.02,
    cluster_cap: float = 0.05,
    seed: int = 0,
) -> np.ndarray:
    """Sampling weights over the samples: task balance, then the stop and cluster caps.

    1. Only training samples (``keep == 1``) get weight.
    2. Task balance: each task family present gets mass ``1 / n_tasks``, spread uniformly
       over its training samples.
    3. Caps: the training samples form groups, the stop samples (cap ``stop_cap``) and, among
       the non-stop samples, one group per L0 code (cap ``cluster_cap``; without codes all
       non-stop samples are one uncapped group). :func:`cap_masses` rescales the groups so
       that a capped group holds exactly its cap and the others keep their proportions;
       within a group the relative weights of step 2 are kept, so the task balance holds
       inside each group but the totals per task may move.
    4. Infeasible caps (``G * cluster_cap + stop_cap < 1``, too few clusters): a warning,
       and the cluster cap is raised to the least feasible value ``(1 - s) / G``, ``s`` the
       stop mass (``min(stop_cap, its step-2 mass)``), so the clusters end equal and the stop
       cap still holds. With no non-stop sample the stop cap cannot hold: a warning.

    Example: one task, 100 samples, 10 stop, 50 in cluster 0, 40 in clusters 1..40 (one each).
    Step 2 gives masses 0.10, 0.50 and 0.01 each; stop and cluster 0 are capped at 0.02 and
    0.05 and the 40 others share 0.93, i.e. 0.02325 each.

    Args:
        ds: The dataset (``stop``, ``keep``, ``task_of_sample`` are used).
        codes_l0: ``[N]`` first-level RVQ code of every sample's chunk (entries of stop
            samples are ignored), or None for no cluster cap.
        stop_cap: Largest share of stop samples (paper: 0.02).
        cluster_cap: Largest share of one L0 cluster (paper: 0.05).
        seed: Unused: the weights are deterministic (kept for a stable signature).

    Returns:
        ``[N]`` float64 weights summing to 1 (0 for ``keep == 0``).
    """
    del seed  # deterministic; no tie-breaking needed
    n = len(ds.stop)
    train = ds.keep.astype(bool)
    if not train.any():
        raise ValueError("build_index: the dataset has no training sample (keep == 1)")
    w = np.zeros(n)
    tasks = np.unique(ds.task_of_sample[train])
    for task in tasks:
        members = train & (ds.task_of_sample == task)
        w[members] = 1.0 / (len(tasks) * members.sum())
    stop = train & (ds.stop == 1)
    # group id: 0 for stop, 1 + cluster rank for non-stop (1 for all non-stop without codes)
    group = np.full(n, -1)
    group[stop] = 0
    nonstop = train & ~stop
    if codes_l0 is None:
        group[nonstop] = 1
        n_clusters = 0
    else:
        codes_l0 = np.asarray(codes_l0)
        if codes_l0.shape != (n,):
            raise ValueError(f"codes_l0: expected shape [{n}], got {list(codes_l0.shape)}")
        _, rank = np.unique(codes_l0[nonstop], return_inverse=True)
        group[nonstop] = 1 + rank
        n_clusters = int(rank.max()) + 1 if rank.size else 0
    n_groups = int(group.max()) + 1
    mass = np.bincount(group[train], weights=w[train], minlength=n_groups)  # [G]
    caps = np.ones(n_groups)
    caps[0] = stop_cap
    if not nonstop.any() and stop.any():
        warnings.warn("build_index: only stop samples; the stop cap cannot hold", stacklevel=2)
        return w / w.sum()
    if n_clusters:
        s = min(stop_cap, mass[0])
        if n_clusters * cluster_cap + s < 1 - 1e-12:
            least = (1 - s) / n_clusters
            warnings.warn(
                f"build_index: cluster_cap {cluster_cap} infeasible with {n_clusters} L0 "
                f"clusters (needs at least {int(np.ceil((1 - s) / cluster_cap))}); "
                f"capping at {least:.4f} instead",
                stacklevel=2,
            )
            cluster_cap = least
        caps[1:] = cluster_cap
    new = cap_masses(mass, caps)  # [G]
    scale = np.divide(new, mass, out=np.zeros_like(new), where=mass > 0)
    w[train] *= scale[group[train]]
    return w / w.sum()
