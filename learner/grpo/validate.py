"""What a rollout result must satisfy before it reaches the trainer, checked against its job.

The wire schema (:mod:`rl_service.net.messages`) already holds every field to its type, shape
pattern and finiteness. Here the rest, that needs the job and the served vocabulary: the
episode is the job's (seed, task, a member the job asked for), its decisions fit the
episode budget, its frames the served image size, each token lies in its own family's range
(an id outside it would index past the LM head), unused RVQ slots follow the job's prefix
length, and every behaviour log-prob is above ``MIN_LOGPROB`` (a finite -1e30 makes the
importance ratio infinite). A result that fails is a failed attempt of its job, never a
crash.

Offers:
    check_result, MIN_LOGPROB.
"""

from __future__ import annotations

import numpy as np

from rl_service.tokens.vocab import DECISION_FAMILIES

__all__ = ["MIN_LOGPROB", "check_result"]

MIN_LOGPROB = -60.0  # nats: exp(new - old) stays finite in float32 (overflow past ~88)


def check_result(result, job, vocab, image_hw: tuple[int, int], max_steps: int) -> str | None:
    """Why ``result`` cannot be one of ``job``'s episodes, or None when it can.

    Args:
        result: A decoded :class:`~rl_service.net.messages.RolloutResult`.
        job: The :class:`~rl_service.net.messages.RolloutJob` it claims to answer.
        vocab: The served :class:`~rl_service.tokens.vocab.Vocabulary`.
        image_hw: ``(height, width)`` of the simulators' frames.
        max_steps: The episode budget (``sim.max_steps``).
    """
    if result.seed != job.seed or result.task != job.task:
        return f"seed / task {result.seed}/{result.task} are not the job's {job.seed}/{job.task}"
    if result.group_index not in job.group_indices:
        return f"group_index {result.group_index} is not one of the job's {list(job.group_indices)}"
    t = len(result.tokens)
    if t > max_steps:
        return f"{t} decisions, more than the episode budget sim.max_steps = {max_steps}"
    if result.frames.shape[1:3] != tuple(image_hw):
        return f"frames of {list(result.frames.shape[1:3])}, expected {list(image_hw)} (H, W)"
    width = 2 + job.prefix_len
    if (result.tokens[:, width:] != -1).any() or (result.tokens[:, :width] < 0).any():
        return f"expected {width} tokens per decision (prefix_len {job.prefix_len}), -1 after"
    for col, family in enumerate(DECISION_FAMILIES[:width]):
        start, count = vocab.offsets[family]
        ids = result.tokens[:, col]
        if ((ids < start) | (ids >= start + count)).any():
            bad = int(ids[(ids < start) | (ids >= start + count)][0])
            return (
                f"token {bad} at position {col} is not a {family} token [{start}, {start + count})"
            )
    lp = result.logprobs[:, :width]
    if (lp < MIN_LOGPROB).any():
        return f"behaviour log-prob {float(lp.min()):.3g} below {MIN_LOGPROB} nats"
    if not np.isfinite(result.reward):
        return "non-finite reward"
    return None
