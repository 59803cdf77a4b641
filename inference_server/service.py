"""The inference service: batched constrained decoding across workers, without the network.

``InferenceService.handle(payloads)`` takes the raw request bytes of one batch window and
returns one reply per request: it validates each request (a bad one gets an error reply, the
others are served), keeps the per-episode frame cache (each frame through the vision encoder
once; entries evicted at episode end or after a timeout), groups episodes by RVQ prefix
length, runs the policy's constrained decoding, and stamps the policy version. Weight
updates are verified (sha256 + HMAC) by :meth:`offer_weights` and applied by
:meth:`apply_pending_weights`, which the server calls between batches.

Offers:
    InferenceService, EpisodeCache, ServiceStats.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from rl_service.messages import (
    InferenceReply,
    InferenceRequest,
    MessageError,
    WeightAssembler,
    WeightChunk,
    decode,
    encode,
)
from rl_service.policy import EpisodeInput, TorchPolicy

__all__ = ["EpisodeCache", "InferenceService", "ServiceStats"]


@dataclass
class _Entry:
    worker: str
    instruction: str
    frames: dict[int, torch.Tensor] = field(default_factory=dict)
    last_used: float = 0.0


class EpisodeCache:
    """Encoded frames per episode id; evicted on request or after ``timeout_s`` unused."""

    def __init__(self, timeout_s: float = 120.0, keep: int = 64) -> None:
        self.timeout_s, self.keep = timeout_s, keep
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

    def evict(self, episode_ids, now: float) -> int:
        """Drop finished episodes and those unused for ``timeout_s``; returns how many went."""
        gone = [e for e in episode_ids if self.entries.pop(e, None) is not None]
        stale = [k for k, v in self.entries.items() if now - v.last_used > self.timeout_s]
        for k in stale:
            del self.entries[k]
        return len(gone) + len(stale)


@dataclass
class ServiceStats:
    """Counters for the status topic."""

    requests: int = 0
    decisions: int = 0
    batches: int = 0
    errors: int = 0
    weight_updates: int = 0
    weight_rejections: int = 0
    last_error: str = ""
    batch_sizes: list[int] = field(default_factory=list)


class InferenceService:
    """Serves a :class:`TorchPolicy` to simulator workers.

    Args:
        policy: The policy (its ``policy_version`` is stamped on replies).
        weight_key: Shared HMAC key for weight updates (None: updates are rejected).
        cache_timeout_s: Episode cache timeout.
        seed: Seed of the sampler.
        temperature: Sampling temperature of requests that sample (``inference.temperature``;
            0 decodes every request greedily); behaviour log-probs are those of the tempered
            distribution.
    """

    def __init__(
        self,
        policy: TorchPolicy,
        weight_key: bytes | None = None,
        cache_timeout_s: float = 120.0,
        seed: int = 0,
        temperature: float = 1.0,
    ) -> None:
        if not temperature >= 0:
            raise ValueError(f"temperature: expected >= 0, got {temperature}")
        self.policy, self.temperature = policy, temperature
        self.cache = EpisodeCache(cache_timeout_s)
        self.stats = ServiceStats()
        self.gen = torch.Generator().manual_seed(seed)
        self._assembler = WeightAssembler(weight_key) if weight_key else None
        self._pending: tuple[int, bytes] | None = None

    # --- requests --------------------------------------------------------------------------

    @dataclass(frozen=True)
    class Parsed:
        """A request decoded once: the request, or the error and the raw bytes it came from."""

        request: InferenceRequest | None
        error: MessageError | None
        data: bytes

        @property
        def worker_id(self) -> str:
            """The requesting worker ("" for an undecodable request)."""
            return self.request.worker_id if self.request is not None else ""

    @classmethod
    def parse(cls, data: bytes) -> InferenceService.Parsed:
        """Decode and validate a request once (the batch window and :meth:`handle` share it)."""
        try:
            return cls.Parsed(decode(data, InferenceRequest), None, data)
        except MessageError as exc:
            return cls.Parsed(None, exc, data)

    def handle(self, payloads: list[bytes | InferenceService.Parsed]) -> list[bytes]:
        """Serve one batch window: one encoded :class:`InferenceReply` per request.

        Requests come as raw bytes or already :meth:`parse`-d.
        """
        now = time.monotonic()
        replies: list[bytes | None] = [None] * len(payloads)
        work: list[tuple[int, InferenceRequest]] = []
        for i, item in enumerate(payloads):
            self.stats.requests += 1
            parsed = item if isinstance(item, InferenceService.Parsed) else self.parse(item)
            try:
                if parsed.error is not None:
                    raise parsed.error
                self._check_episodes(parsed.request, now)
                work.append((i, parsed.request))
            except MessageError as exc:
                rid = parsed.request.request_id if parsed.request else self._request_id(parsed.data)
                replies[i] = self._error(rid, str(exc))
        if work:
            try:
                for i, reply in self._decode_batch(work, now):
                    replies[i] = encode(reply)
            except Exception as exc:  # noqa: BLE001 - any failure fails this window only
                for i, req in work:
                    replies[i] = self._error(req.request_id, f"inference failed: {exc}")
        return [r if r is not None else self._error("", "internal error") for r in replies]

    def _check_episodes(self, req: InferenceRequest, now: float) -> None:
        for ep, step in zip(req.episode_ids, req.step_index.tolist(), strict=True):
            if step == 0:
                continue
            entry = self.cache.get(ep, now)
            if entry is None:
                raise MessageError(
                    "episode_ids",
                    f"episode {ep!r} at step {step} is not cached "
                    "(never started with step 0, or evicted); restart it",
                )
            if step - 1 not in entry.frames and step not in entry.frames:
                raise MessageError(
                    "step_index",
                    f"episode {ep!r}: expected step {max(entry.frames) + 1}, got {step}",
                )

    def _decode_batch(self, work: list[tuple[int, InferenceRequest]], now: float):
        frames = torch.from_numpy(np.concatenate([r.frames for _, r in work]))
        with torch.no_grad():
            feats = self.policy.encode_frames(frames)  # [sum B, P, d], newest frames only
        k = 0
        rows: list[tuple[int, int, int, EpisodeInput]] = []  # (request, row, prefix, input)
        for i, req in work:
            for b, (ep, step) in enumerate(
                zip(req.episode_ids, req.step_index.tolist(), strict=True)
            ):
                entry = (
                    self.cache.start(ep, req.worker_id, req.instructions[b], now)
                    if step == 0
                    else self.cache.get(ep, now)
                )
                entry.frames[step] = feats[k]
                k += 1
                keep = set(self.policy.needed_steps(step))
                for s in [s for s in entry.frames if s not in keep and s < step - self.cache.keep]:
                    del entry.frames[s]
                rows.append(
                    (i, b, req.prefix_len, EpisodeInput(entry.instruction, entry.frames, step))
                )
            self.cache.evict(req.finished_episodes, now)
        out_tokens = {i: np.full((len(r.episode_ids), 5), -1, np.int32) for i, r in work}
        out_lp = {i: np.zeros((len(r.episode_ids), 5), np.float32) for i, r in work}
        sample = {i: r.sample for i, r in work}
        for prefix in sorted({p for _, _, p, _ in rows}):
            for greedy in (False, True):
                group = [x for x in rows if x[2] == prefix and (not sample[x[0]]) == greedy]
                if not group:
                    continue
                with torch.no_grad():
                    ctx = self.policy.context([x[3] for x in group])
                    tokens, lp = self.policy.sample(
                        ctx, 2 + prefix, greedy, self.gen, self.temperature
                    )
                for (i, b, _, _), t, p in zip(group, tokens.numpy(), lp.numpy(), strict=True):
                    out_tokens[i][b, : 2 + prefix] = t
                    out_lp[i][b, : 2 + prefix] = p
                self.stats.batch_sizes.append(len(group))
        self.stats.batches += 1
        for i, req in work:
            self.stats.decisions += len(req.episode_ids)
            yield (
                i,
                InferenceReply(
                    request_id=req.request_id,
                    policy_version=self.policy.policy_version,
                    tokens=out_tokens[i],
                    logprobs=out_lp[i],
                    error="",
                ),
            )

    def _error(self, request_id: str, text: str) -> bytes:
        self.stats.errors += 1
        self.stats.last_error = text[:300]
        return encode(
            InferenceReply.failure(request_id or "unknown", text[:1000], self.policy.policy_version)
        )

    @staticmethod
    def _request_id(data: bytes) -> str:
        """Best-effort request id of an undecodable request (for the error reply)."""
        try:
            import msgpack

            obj = msgpack.unpackb(data, raw=False, max_bin_len=0, max_str_len=256)
            rid = obj.get("request_id", "") if isinstance(obj, dict) else ""
            return rid if isinstance(rid, str) and rid.isprintable() and len(rid) < 128 else ""
        except Exception:  # noqa: BLE001 - garbage is expected here
            return ""

    def expected_workers(self, within_s: float = 1.0) -> set[str]:
        """Workers with episodes under way (served within ``within_s``).

        Their next request is coming, so a batch window may wait for it.
        """
        now = time.monotonic()
        return {e.worker for e in self.cache.entries.values() if now - e.last_used <= within_s}

    # --- weights ---------------------------------------------------------------------------

    def offer_weights(self, chunk: WeightChunk) -> bool:
        """Feed a weight chunk; True when a complete, verified version is pending.

        A chunk that fails verification is counted as a rejection (and reported on status).
        """
        if self._assembler is None:
            self.stats.weight_rejections += 1
            self.stats.last_error = "weight update rejected: this server has no fleet key"
            return False
        try:
            payload = self._assembler.add(chunk)
        except MessageError as exc:
            self.stats.weight_rejections += 1
            self.stats.last_error = f"weight update rejected: {exc}"
            return False
        if payload is None:
            return False
        self._pending = (chunk.version, payload)
        return True

    def apply_pending_weights(self) -> bool:
        """Swap in verified weights (call between batches); True if the version changed."""
        if self._pending is None:
            return False
        from safetensors.torch import load as load_tensors

        version, payload = self._pending
        self._pending = None
        try:
            state = load_tensors(payload)
            self.policy.model.load_state_dict(state, strict=True)
        except (RuntimeError, ValueError) as exc:
            self.stats.weight_rejections += 1
            self.stats.last_error = f"weight update v{version} not loadable: {exc}"
            return False
        self.policy.policy_version = version
        self.stats.weight_updates += 1
        return True
