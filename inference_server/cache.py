"""The inference server's frame cache: each episode's encoded frames, kept between decisions.

Each frame goes through the vision encoder once; the cache holds the encoded frames of
each episode, at most ``inference.max_cached_episodes`` episodes, dropped at episode end
(``finished_episodes``) or after ``inference.cache_timeout_s`` unused. With the encoded
frames it keeps the frames themselves and the weights generation that encoded them, so an
episode that spans a weight swap has its history encoded again by the new weights (its
decisions after the swap are then exactly the new policy's).

Offers:
    EpisodeCache, encode_again.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

__all__ = ["EpisodeCache", "encode_again"]


@dataclass
class _Entry:
    worker: str
    instruction: str
    frames: dict[int, torch.Tensor] = field(default_factory=dict)
    last_used: float = 0.0
    last_step: int = 0  # the newest decision served
    raw: dict[int, np.ndarray] = field(default_factory=dict)  # the frames, [H, W, 3] uint8
    weights: int = 0  # the service's weights generation whose encoder made ``frames``


class EpisodeCache:
    """Encoded frames per episode id; evicted on request or after ``timeout_s`` unused.

    Args:
        timeout_s: An entry unused this long is dropped by :meth:`evict` and :meth:`sweep`.
        keep: Recent frames kept beyond those the history plan needs, decisions.
        capacity: Most entries; :meth:`room` says whether more fit.
    """

    def __init__(self, timeout_s: float = 120.0, keep: int = 64, capacity: int = 4096) -> None:
        self.timeout_s, self.keep, self.capacity = timeout_s, keep, capacity
        self.entries: dict[str, _Entry] = {}

    def start(self, episode_id: str, worker: str, instruction: str, now: float) -> _Entry:
        """A new episode (step 0): replaces any stale entry of the same id."""
        entry = _Entry(worker, instruction, {}, now)
        self.entries[episode_id] = entry
        return entry

    def get(self, episode_id: str, now: float) -> _Entry | None:
        """The entry of a running episode, or None if unknown (never started or evicted)."""
        entry = self.entries.get(episode_id)
        if entry is not None:
            entry.last_used = now
        return entry

    def sweep(self, now: float) -> int:
        """Drop the entries unused for ``timeout_s``; returns how many went."""
        stale = [k for k, v in self.entries.items() if now - v.last_used > self.timeout_s]
        for k in stale:
            del self.entries[k]
        return len(stale)

    def evict(self, episode_ids, now: float, worker: str | None = None) -> int:
        """Drop finished episodes and those unused for ``timeout_s``; returns how many went.

        With ``worker``, only that worker's own episodes are dropped (a request cannot end
        another worker's episodes).
        """
        gone = [
            e
            for e in episode_ids
            if e in self.entries and (worker is None or self.entries[e].worker == worker)
        ]
        for e in gone:
            del self.entries[e]
        return len(gone) + self.sweep(now)

    def room(self, new: int, now: float) -> bool:
        """Whether ``new`` more entries fit (stale ones are swept first when they do not)."""
        if len(self.entries) + new <= self.capacity:
            return True
        self.sweep(now)
        return len(self.entries) + new <= self.capacity


def encode_again(cache: EpisodeCache, rows, encode, generation: int) -> int:
    """Encode the cached frames of episodes that began before a weight swap again.

    An episode's decisions after a swap must be the new policy's: its history's encoded
    frames are those of the new vision encoder (the learner re-scores each decision with
    the weights that served it). Every cached frame of such an episode is encoded in one
    ``encode`` call and set on its row (``row.refresh``: all of them, ``row.history``: those
    its context reads); the cache takes them only when the batch succeeds.

    Args:
        cache: The service's cache.
        rows: The batch's rows (``episode``, ``step``, ``history``, ``refresh``).
        encode: The served policy's ``encode_frames`` (``[N, H, W, 3]`` uint8 in).
        generation: The service's weights generation now.

    Returns:
        The frames encoded again.
    """
    stale = []
    for x in rows:
        entry = cache.entries.get(x.episode) if x.step else None
        if entry is not None and entry.weights != generation:
            stale.append((x, entry, sorted(entry.raw)))
    if not stale:
        return 0
    raws = np.stack([e.raw[s] for _, e, steps in stale for s in steps])  # [N, H, W, 3]
    feats = encode(torch.from_numpy(raws))  # [N, P, d]
    k = 0
    for x, _, steps in stale:
        x.refresh = {s: feats[k + i] for i, s in enumerate(steps)}
        k += len(steps)
        x.history = {s: x.refresh[s] for s in x.history}
    return len(raws)
