"""The inference service: batched constrained decoding across workers, without the network.

``InferenceService.handle(payloads)`` takes the raw request bytes of one batch window and
returns one reply per request. Each request is admitted on its own before anything is
batched: schema, episode count (at most ``inference.max_batch``), frame shape and dtype of
the served policy, instruction sizes, prefix length, and the step order of each episode
against the per-episode history cache (room for its new episodes included). A request that
fails gets an error reply naming what was wrong and never reaches the batch. The admitted
requests are decoded in one batch; if that fails, each is retried alone, so only the
request at fault gets an error. The cache is changed only by a decode that succeeded.

The cache holds the encoded frames of each episode (each frame through the vision encoder
once), at most ``inference.max_cached_episodes`` episodes, dropped at episode end
(``finished_episodes``) or after ``inference.cache_timeout_s`` unused. Weight updates are
verified chunk by chunk by :meth:`InferenceService.offer_weights` and applied by
:meth:`InferenceService.apply_pending_weights`, which the server calls between batches; a
signed payload that does not load into the served model is counted and the old weights
stay. Weights belong to a (run id, epoch): the service follows the learner's current one
(:meth:`InferenceService.follow`, from the learner's signed announcement), takes a newer
epoch of its run at once (a restarted learner republishes), and refuses an older epoch or
another run, so a resumed or new run is served its own weights even where its version
numbers are lower than those served before.

Admission (the bounds and the checks of one request) is :mod:`inference_server.admission`,
the frame cache :mod:`inference_server.cache`, which weight chunks are taken (verification,
run and epoch, version floor, the version pending) :mod:`inference_server.intake`.

Offers:
    InferenceService, ServiceStats.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from inference_server.admission import ServiceLimits, admit
from inference_server.cache import EpisodeCache, encode_again
from inference_server.intake import WeightIntake
from inference_server.weights import VersionFloor, loadable, vision_digest
from rl_service.config import InferenceConfig
from rl_service.interfaces import PolicyBackend
from rl_service.net.messages import (
    InferenceReply,
    InferenceRequest,
    MessageError,
    WeightChunk,
    decode,
    encode,
)
from rl_service.net.signing import LearnerVerifier
from rl_service.policy import EpisodeInput, apply_published

__all__ = ["InferenceService", "ServiceStats"]


@dataclass
class ServiceStats:
    """Counters for the status topic."""

    requests: int = 0
    decisions: int = 0
    batches: int = 0
    errors: int = 0  # error replies
    refused: int = 0  # requests refused before batching (bad or over a bound)
    batch_retries: int = 0  # batches that failed and were retried request by request
    weight_updates: int = 0
    weight_rejections: int = 0  # chunks that failed verification or a bound
    weight_load_errors: int = 0  # signed payloads that did not load into the model
    weight_stale: int = 0  # signed chunks of an older epoch or another run than followed
    weight_below_floor: int = 0  # signed chunks older than the version floor (replays)
    vision_unchanged: int = 0  # swaps that left the vision encoder as it was (no re-encode)
    frames_reencoded: int = 0  # cached frames encoded again after a weight swap
    last_error: str = ""
    batch_sizes: list[int] = field(default_factory=list)


@dataclass
class _Row:
    """One episode of an admitted request, ready to decode."""

    request: int  # index into the window
    b: int  # row in the request
    episode: str
    step: int
    instruction: str
    history: dict[int, torch.Tensor]  # the cached frames the context of ``step`` reads
    refresh: dict[int, torch.Tensor] | None = None  # every cached frame, encoded again


class InferenceService:
    """Serves a policy of either backend (``TorchPolicy`` or ``HFPolicy``) to simulator workers.

    The frame cache holds what the policy's ``encode_frames`` returns (for a Hugging Face
    policy the vision tower's merged tokens with their deepstack features), and weight
    updates are what the learner publishes (:func:`rl_service.policy.publishable`: the
    whole state, or only the LoRA adapter tensors).

    Args:
        policy: The policy (its ``policy_version`` is stamped on replies).
        learner_key: The learner's public key: weight updates must be signed by its
            private key (None: updates are rejected).
        cache_timeout_s: Episode cache timeout.
        seed: Seed of the sampler.
        temperature: Sampling temperature of requests that sample (``inference.temperature``;
            0 decodes every request greedily); behaviour log-probs are those of the tempered
            distribution.
        limits: The bounds on requests, the cache and weight chunks (default: those of the
            default ``inference`` config).
        clock: Seconds of a monotonic clock (the cache's timeouts; tests pass their own).
        log: ``log(reason, line)`` for each refused request and weight chunk (the server
            passes a :class:`~rl_service.runtime.ratelog.RateLimitedLog`; default: none).
        floor: The oldest weights taken (default: the policy's version, kept in memory).
        swap_delay_s: Seconds a verified version waits before :meth:`apply_pending_weights`
            swaps it in, while batches go on with the old weights: a stand-in for a large
            model's slow load, for tests and the chaos bench (``$NAVRL_INFER_SWAP_DELAY_S``
            of ``navrl infer-server``); 0 swaps at the first call.
    """

    def __init__(
        self,
        policy: PolicyBackend,
        learner_key: LearnerVerifier | None = None,
        cache_timeout_s: float = 120.0,
        seed: int = 0,
        temperature: float = 1.0,
        limits: ServiceLimits | None = None,
        clock: Callable[[], float] = time.monotonic,
        log: Callable[[str, str], object] | None = None,
        floor: VersionFloor | None = None,
        swap_delay_s: float = 0.0,
    ) -> None:
        if not temperature >= 0:
            raise ValueError(f"temperature: expected >= 0, got {temperature}")
        self.policy, self.temperature, self.clock = policy, temperature, clock
        self.log = log or (lambda reason, line: None)
        self.limits = limits or ServiceLimits.from_config(InferenceConfig())
        self.cache = EpisodeCache(cache_timeout_s, capacity=self.limits.max_cached_episodes)
        self.stats = ServiceStats()
        self.gen = torch.Generator(getattr(policy, "device", "cpu")).manual_seed(seed)
        self.intake = WeightIntake(  # which weight chunks are taken; the version pending
            learner_key,
            self.limits,
            self.stats,
            floor or VersionFloor(policy.policy_version),
            clock,
            self.log,
            swap_delay_s,
        )
        self.weights_generation = 0  # vision-encoder changes so far: the cache's frames name theirs
        self._vision = vision_digest(policy)  # of the encoder that made the cached frames
        self.weights_digest = ""  # BLAKE2b of the payload served ("": the checkpoint's)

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

        @property
        def episodes(self) -> int:
            """Episodes the request asks for (1 for an undecodable one)."""
            return len(self.request.episode_ids) if self.request is not None else 1

    @classmethod
    def parse(cls, data: bytes) -> InferenceService.Parsed:
        """Decode and validate a request once (the batch window and :meth:`handle` share it)."""
        try:
            return cls.Parsed(decode(data, InferenceRequest), None, data)
        except MessageError as exc:
            return cls.Parsed(None, exc, data)

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """``(H, W, 3)`` of the frames the served policy's vision encoder takes."""
        return tuple(self.policy.frame_shape)

    def handle(self, payloads: list[bytes | InferenceService.Parsed]) -> list[bytes]:
        """Serve one batch window: one encoded :class:`InferenceReply` per request.

        Requests come as raw bytes or already :meth:`parse`-d. Each is admitted on its own
        (a refused one gets its error reply), the admitted ones are decoded together, and a
        failed batch is retried request by request.
        """
        now = self.clock()
        replies: list[bytes | None] = [None] * len(payloads)
        work: list[tuple[int, InferenceRequest]] = []
        claimed: set[str] = set()  # episodes of the requests admitted so far in this window
        new_episodes = 0  # cache entries they will add
        for i, item in enumerate(payloads):
            self.stats.requests += 1
            parsed = item if isinstance(item, InferenceService.Parsed) else self.parse(item)
            req = parsed.request
            try:
                if parsed.error is not None:
                    raise parsed.error
                new_episodes += admit(
                    req, self.policy, self.cache, self.limits, now, claimed, new_episodes
                )
                claimed.update(req.episode_ids)
                work.append((i, req))
            except Exception as exc:  # noqa: BLE001 - a bad request fails alone
                self.stats.refused += 1
                rid = req.request_id if req is not None else self.request_id_of(parsed.data)
                text = str(exc) if isinstance(exc, MessageError) else f"request refused: {exc!r}"
                field = exc.field if isinstance(exc, MessageError) else type(exc).__name__
                self.log(f"refused request ({field})", f"refused request {rid!r}: {text}"[:500])
                replies[i] = self._error(rid, text)
        if work:
            try:
                for i, reply in self._decode(work, now):
                    replies[i] = encode(reply)
            except Exception:  # noqa: BLE001 - retried one by one below
                self.stats.batch_retries += 1
                for i, req in work:
                    try:
                        ((_, reply),) = self._decode([(i, req)], now)
                        replies[i] = encode(reply)
                    except Exception as exc:  # noqa: BLE001 - this request alone fails
                        replies[i] = self._error(
                            req.request_id, f"inference failed: {type(exc).__name__}: {exc}"
                        )
        return [r if r is not None else self._error("", "internal error") for r in replies]

    def _decode(self, work: list[tuple[int, InferenceRequest]], now: float):
        """Decodes admitted requests together; returns [(window index, reply)].

        Nothing in the cache changes unless every forward pass succeeded.
        """
        frames = torch.from_numpy(np.concatenate([r.frames for _, r in work]))  # [N, H, W, 3]
        with torch.no_grad():
            feats = self.policy.encode_frames(frames)  # [N, P, d], newest frames only
        if feats.shape[0] != frames.shape[0]:
            raise RuntimeError(f"encoder returned {feats.shape[0]} rows for {frames.shape[0]}")
        rows: list[_Row] = []
        for i, req in work:
            for b, (ep, step) in enumerate(
                zip(req.episode_ids, req.step_index.tolist(), strict=True)
            ):
                if step == 0:
                    instruction, history = req.instructions[b], {}
                else:
                    entry = self.cache.entries[ep]
                    instruction = entry.instruction
                    needed = self.policy.needed_steps(step)
                    history = {s: entry.frames[s] for s in needed if s != step}
                rows.append(_Row(i, b, ep, step, instruction, history))
        feat_of = {id(r): feats[k] for k, r in enumerate(rows)}
        raw_of = {id(r): frames[k].numpy().copy() for k, r in enumerate(rows)}  # [H, W, 3]
        self._encode_again(rows)
        out_tokens = {i: np.full((len(r.episode_ids), 5), -1, np.int32) for i, r in work}
        out_lp = {i: np.zeros((len(r.episode_ids), 5), np.float32) for i, r in work}
        req_of = dict(work)
        sizes = []
        for prefix in sorted({r.prefix_len for _, r in work}):
            for greedy in (False, True):
                group = [
                    x
                    for x in rows
                    if req_of[x.request].prefix_len == prefix
                    and (not req_of[x.request].sample) == greedy
                ]
                if not group:
                    continue
                inputs = [
                    EpisodeInput(x.instruction, {**x.history, x.step: feat_of[id(x)]}, x.step)
                    for x in group
                ]
                with torch.no_grad():
                    ctx = self.policy.context(inputs)
                    tokens, lp = self.policy.sample(
                        ctx, 2 + prefix, greedy, self.gen, self.temperature
                    )
                tokens, lp = tokens.cpu().numpy(), lp.float().cpu().numpy()  # [G, 2 + L]
                if not np.isfinite(lp).all():
                    raise FloatingPointError("non-finite log-probs from the policy")
                for x, t, p in zip(group, tokens, lp, strict=True):
                    out_tokens[x.request][x.b, : 2 + prefix] = t
                    out_lp[x.request][x.b, : 2 + prefix] = p
                sizes.append(len(group))
        replies = [
            (
                i,
                InferenceReply(
                    request_id=req.request_id,
                    policy_version=self.policy.policy_version,
                    tokens=out_tokens[i],
                    logprobs=out_lp[i],
                    error="",
                    run_id=self.served_run,
                    epoch=self.served_epoch,
                ),
            )
            for i, req in work
        ]  # built (and validated) before the cache changes
        self._commit(rows, feat_of, work, now, raw_of)
        self.stats.batch_sizes.extend(sizes)
        self.stats.batches += 1
        self.stats.decisions += len(rows)
        return replies

    def _encode_again(self, rows: list[_Row]) -> None:
        """Episodes that began before a weight swap: their cached frames encoded again."""
        with torch.no_grad():
            n = encode_again(self.cache, rows, self.policy.encode_frames, self.weights_generation)
        self.stats.frames_reencoded += n

    def _commit(self, rows: list[_Row], feat_of, work, now: float, raw_of=None) -> None:
        """Stores the newest frames of a decoded batch and drops finished episodes."""
        worker = {i: req.worker_id for i, req in work}
        for x in rows:
            entry = self.cache.entries.get(x.episode) if x.step else None
            if entry is None:  # step 0, or an entry another request of the batch finished
                entry = self.cache.start(x.episode, worker[x.request], x.instruction, now)
                entry.frames.update(x.history)
                entry.weights = self.weights_generation
            elif x.refresh is not None:  # encoded again by the weights served now
                entry.frames, entry.weights = dict(x.refresh), self.weights_generation
            entry.frames[x.step] = feat_of[id(x)]
            if raw_of is not None:
                entry.raw[x.step] = raw_of[id(x)]
            entry.last_step, entry.last_used = x.step, now
            keep = set(self.policy.needed_steps(x.step))
            for s in [s for s in entry.frames if s not in keep and s < x.step - self.cache.keep]:
                del entry.frames[s]
            for s in [s for s in entry.raw if s not in entry.frames]:
                del entry.raw[s]
        for _, req in work:
            self.cache.evict(req.finished_episodes, now, req.worker_id)

    def _error(self, request_id: str, text: str) -> bytes:
        self.stats.errors += 1
        self.stats.last_error = text[:300]
        return encode(
            InferenceReply.failure(request_id or "unknown", text[:1000], self.policy.policy_version)
        )

    @staticmethod
    def request_id_of(data: bytes) -> str:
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
        now = self.clock()
        return {e.worker for e in self.cache.entries.values() if now - e.last_used <= within_s}

    # --- weights ---------------------------------------------------------------------------

    @property
    def floor(self) -> VersionFloor:
        """The oldest weights taken."""
        return self.intake.floor

    @property
    def served_run(self) -> str:
        """The run id of the weights served ("": the checkpoint's)."""
        return self.intake.served_run

    @property
    def served_epoch(self) -> int:
        """The epoch of the weights served (0: the checkpoint's)."""
        return self.intake.served_epoch

    @property
    def target(self) -> tuple[str, int] | None:
        """The learner's current (run, epoch), once announced (:meth:`follow`)."""
        return self.intake.target

    @property
    def _assembler(self):
        """The intake's chunk assembler (tests read the bytes it holds)."""
        return self.intake.assembler

    @property
    def weight_evictions(self) -> int:
        """Unfinished weight versions dropped to make room for another."""
        return self.intake.evictions

    def reject_weights(self, reason: str) -> None:
        """Count a weight chunk refused before it reached :meth:`offer_weights` (undecodable)."""
        self.intake.reject(reason)

    def follow(self, run_id: str, epoch: int) -> None:
        """Follow the learner's current (run, epoch) (from its signed announcement).

        Chunks of another run or an older epoch are refused from now on; a verified version
        of another scope that waits to be applied is dropped.
        """
        self.intake.follow(run_id, epoch)

    def offer_weights(self, chunk: WeightChunk) -> bool:
        """Feed a weight chunk; True when a complete, verified version is pending.

        Each chunk is verified on arrival (:class:`~inference_server.intake.WeightIntake`);
        one that fails verification or a bound is counted as a rejection (and reported on
        status), and nothing of it is kept. A signed chunk of another run or an older epoch
        than followed is counted in ``weight_stale``; a newer epoch of the run starts a
        fresh assembly. Thread-safe with :meth:`apply_pending_weights`.
        """
        return self.intake.offer(chunk)

    def apply_pending_weights(self) -> bool:
        """Swap in verified weights (call between batches); True if the version changed.

        The payload must be safetensors holding exactly the served policy's published tensors
        (:func:`rl_service.policy.published_layout`: names, shapes, dtypes), all finite;
        anything else (not safetensors, a truncated file, other tensors) is counted in
        ``weight_load_errors`` and the old weights keep serving.
        """
        pending = self.intake.due()  # after swap_delay_s; not below the floor
        if pending is None:
            return False
        run_id, epoch, version, payload = pending
        try:
            state = loadable(self.policy, payload)
            apply_published(self.policy, state)
        except Exception as exc:  # noqa: BLE001 - SafetensorError and every other load error
            self.stats.weight_load_errors += 1
            self.stats.last_error = (
                f"weight update v{version} not loadable: {type(exc).__name__}: {exc}"
            )[:300]
            return False
        self.intake.served(run_id, epoch)
        self.policy.policy_version = version
        self.floor.raise_to(run_id, epoch, version)
        self.weights_digest = hashlib.blake2b(payload, digest_size=16).hexdigest()
        vision = vision_digest(self.policy)
        if vision is None or vision != self._vision:
            self._vision = vision
            self.weights_generation += 1  # the cache's encoded frames are the old encoder's
        else:
            self.stats.vision_unchanged += 1  # cached frames stay exact: nothing to re-encode
        self.stats.weight_updates += 1
        return True
