"""The learner's one seeding scheme: every consumer of randomness its own stream of one seed.

A run's ``learner.seed`` becomes one :class:`numpy.random.SeedSequence`, spawned once per
consumer in the fixed order of :data:`CONSUMERS`, so no two consumers share a stream (two
generators built from the same integer would draw the same numbers) and each stream is a
function of the seed alone:

- ``sampler``: the pool sampler's pass orders and bin choices
  (:class:`~learner.grpo.pool.PoolSampler`);
- ``subsets``: the trainer's event-stratified decision subsets
  (:func:`~learner.grpo.loss.stratified_decisions`);
- ``placebo``: the placebo's permutations of the advantages within each group; apart from
  ``subsets``, so a GRPO run and its placebo of one seed keep the same decision subsets of
  the same rollouts (the placebo's extra draws do not shift them);
- ``torch``: the process's global torch generator (LoRA dropout, anything else in torch);
- ``rollouts``: an in-process sampler of rollouts (``navrl probe-grad``'s inference service).

A consumer added later goes at the end of :data:`CONSUMERS`: the children of a
``SeedSequence`` are numbered, so the earlier consumers' streams stay what they were. A
resumed run does not re-seed: it restores each generator's saved state
(:mod:`learner.grpo.rngstate`).

Offers:
    CONSUMERS, SEEDING, seed_streams, generator, torch_seed.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CONSUMERS", "SEEDING", "generator", "seed_streams", "torch_seed"]

CONSUMERS = ("sampler", "subsets", "placebo", "torch", "rollouts")
SEEDING = "seedsequence-v1"  # written into the learner state: how its generators were seeded


def seed_streams(seed: int) -> dict[str, np.random.SeedSequence]:
    """``consumer -> its SeedSequence``: the children of ``SeedSequence(seed)``, in order.

    Raises:
        ValueError: ``seed`` is not a non-negative integer.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"learner seed: expected an integer >= 0, got {seed!r}")
    children = np.random.SeedSequence(int(seed)).spawn(len(CONSUMERS))
    return dict(zip(CONSUMERS, children, strict=True))


def generator(seed: int, consumer: str) -> np.random.Generator:
    """The numpy generator of one consumer of the run seeded ``seed``.

    Raises:
        ValueError: An unknown consumer (the known ones are named) or a bad seed.
    """
    if consumer not in CONSUMERS:
        raise ValueError(f"seed consumer: expected one of {CONSUMERS}, got {consumer!r}")
    return np.random.default_rng(seed_streams(seed)[consumer])


def torch_seed(seed: int, consumer: str = "torch") -> int:
    """An integer seed for a torch generator from one consumer's stream (63 bits)."""
    if consumer not in CONSUMERS:
        raise ValueError(f"seed consumer: expected one of {CONSUMERS}, got {consumer!r}")
    word = seed_streams(seed)[consumer].generate_state(1, np.uint64)[0]
    return int(word >> np.uint64(1))
