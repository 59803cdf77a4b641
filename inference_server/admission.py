"""What an inference server admits: the bounds it enforces and the checks of one request.

Each request is admitted on its own before anything is batched: episode count (at most
``inference.max_batch``), frame shape and dtype of the served policy, instruction sizes,
prefix length, and the step order of each episode against the per-episode frame cache (room
for its new episodes included). A refused request gets an error naming the field, what was
expected and what arrived, and never reaches the batch. This changes with the request schema
and the bounds; batching and decoding are :mod:`inference_server.service`.

Offers:
    ServiceLimits, admit, refused.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inference_server.cache import EpisodeCache
from rl_service.config import InferenceConfig
from rl_service.interfaces import PolicyBackend
from rl_service.net.messages import InferenceRequest, MessageError

__all__ = ["ServiceLimits", "admit", "refused"]


@dataclass(frozen=True)
class ServiceLimits:
    """The bounds a server enforces (``inference.*`` keys of the same names)."""

    max_batch: int  # episodes per request, and per batch window
    max_cached_episodes: int  # episodes in the history cache
    max_instruction_bytes: int  # UTF-8 bytes of one instruction
    max_weight_chunk_bytes: int  # data bytes of one weight chunk
    max_weight_chunks_in_flight: int  # chunks held for unfinished weight versions
    max_weight_versions_in_flight: int  # unfinished weight versions

    @classmethod
    def from_config(cls, inference: InferenceConfig) -> ServiceLimits:
        """The limits of an ``inference`` config section."""
        return cls(
            max_batch=inference.max_batch,
            max_cached_episodes=inference.max_cached_episodes,
            max_instruction_bytes=inference.max_instruction_bytes,
            max_weight_chunk_bytes=inference.max_weight_chunk_bytes,
            max_weight_chunks_in_flight=inference.max_weight_chunks_in_flight,
            max_weight_versions_in_flight=inference.max_weight_versions_in_flight,
        )


def refused(field: str, detail: str) -> MessageError:
    """The error of a request that fails admission, named like a decoding error."""
    return MessageError(field, detail, "InferenceRequest")


def admit(
    req: InferenceRequest,
    policy: PolicyBackend,
    cache: EpisodeCache,
    limits: ServiceLimits,
    now: float,
    claimed: set[str],
    pending: int,
) -> int:
    """Checks a request against the served policy and the cache; returns its new episodes.

    Args:
        req: The decoded request.
        policy: The served policy (frame shape, RVQ levels, history plan).
        cache: The frame cache (steps served so far; room for new episodes).
        limits: The server's bounds.
        now: The cache clock's time.
        claimed: Episodes of the requests admitted before this one in the window.
        pending: New cache entries those requests will add.

    Raises:
        MessageError: naming the field that is wrong, what was expected and what arrived.
    """
    lim, frame_shape = limits, tuple(policy.frame_shape)
    n = len(req.episode_ids)
    if n > lim.max_batch:
        raise refused(
            "episode_ids",
            f"expected at most inference.max_batch = {lim.max_batch} episodes per request, got {n}",
        )
    if req.frames.dtype != np.uint8 or req.frames.shape[1:] != frame_shape:
        raise refused(
            "frames",
            f"expected uint8 frames of shape [B, {', '.join(map(str, frame_shape))}] "
            f"(the served policy's input), got {req.frames.dtype} "
            f"{list(req.frames.shape)}",
        )
    levels = policy.vocab.levels
    if not 1 <= req.prefix_len <= levels:
        raise refused(
            "prefix_len",
            f"expected 1 to {levels} (the policy's RVQ levels), got {req.prefix_len}",
        )
    for b, text in enumerate(req.instructions):
        size = len(text.encode("utf-8"))
        if size > lim.max_instruction_bytes:
            raise refused(
                f"instructions.{b}",
                f"expected at most inference.max_instruction_bytes = "
                f"{lim.max_instruction_bytes} UTF-8 bytes, got {size}",
            )
    new = 0
    for ep, step in zip(req.episode_ids, req.step_index.tolist(), strict=True):
        if ep in claimed:
            raise refused("episode_ids", f"episode {ep!r} is also in another request of this batch")
        entry = cache.entries.get(ep)
        if step == 0:
            new += entry is None
            continue
        if entry is None:
            raise refused(
                "episode_ids",
                f"episode {ep!r} at step {step} is not cached "
                "(never started with step 0, or evicted); restart it",
            )
        if entry.worker != req.worker_id:
            raise refused(
                "worker_id",
                f"episode {ep!r} belongs to worker {entry.worker!r}, got a request of "
                f"{req.worker_id!r}",
            )
        if step not in (entry.last_step, entry.last_step + 1):
            raise refused(
                "step_index",
                f"episode {ep!r}: expected step {entry.last_step + 1} "
                f"(or {entry.last_step} again), got {step}",
            )
        missing = [s for s in policy.needed_steps(step) if s != step and s not in entry.frames]
        if missing:
            raise refused(
                "step_index",
                f"episode {ep!r} at step {step}: history frames {missing[:4]} are no longer "
                "cached; restart it",
            )
    if new and not cache.room(pending + new, now):
        raise refused(
            "episode_ids",
            f"expected room for {new} new episodes in the frame cache, but it holds "
            f"{len(cache.entries)} of inference.max_cached_episodes = "
            f"{cache.capacity} (finish episodes with finished_episodes, or wait "
            f"{cache.timeout_s:g} s for idle ones to expire)",
        )
    return new
