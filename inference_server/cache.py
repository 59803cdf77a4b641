"""The inference server's frame cache: each episode's encoded frames, kept between decisions.

Each frame goes through the vision encoder once; the cache holds the encoded frames of
each episode, at most ``inference.max_cached_episodes`` episodes, dropped at episode end
(``finished_episodes``) or after ``inference.cache_timeout_s`` unused.

Offers:
    EpisodeCache.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

__all__ = ["EpisodeCache"]


@dataclass
class _Entry:
    worker: str
    instruction: str
    frames: dict[int, torch.Tensor] = field(default_factory=dict)
    last_used: float = 0.0
    last_step: int = 0  # the newest decision served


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
