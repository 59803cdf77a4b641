"""``navrl infer-server``: the inference service on a zenoh queryable.

Zenoh callbacks only check and enqueue: a query whose payload does not open under the
fleet key (:mod:`rl_service.net.envelope`; unsigned, forged, replayed, of another run) is
dropped unanswered and counted on status. The main loop takes the first waiting query,
keeps collecting until ``inference.max_batch`` episodes or ``inference.max_wait_ms`` have
passed (a request that would take the window past ``max_batch`` waits for the next one),
serves the window (:meth:`InferenceService.handle` admits each request on its own and
retries a failed batch request by request), replies to every query with a reply sealed and
bound to its request, applies verified weights between batches, and publishes status.
Weight chunks that opened go from the subscriber through an inbox bounded in bytes (a chunk
over ``inference.max_weight_chunk_bytes`` is dropped at once; a full inbox holds the
publisher back, then drops) to a verifier thread that checks each chunk's signature (the
learner's key pair's) as it arrives. The server follows the (run, epoch) of the announced
learner and announces the (run, epoch, version) it serves
(:class:`~rl_service.net.membership.Announcer`), so the learner republishes to a server that
serves anything else. SIGINT / SIGTERM stop it. ``$NAVRL_INFER_SWAP_DELAY_S`` (seconds,
default 0) holds each verified version that long before the swap while batches go on with
the old weights: a server slow to swap, for tests and ``navrl bench chaos``.

Offers:
    main, ServerArgs, WeightInbox.
"""

from __future__ import annotations

import collections
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass

from inference_server.admission import ServiceLimits
from inference_server.service import InferenceService
from inference_server.weights import VersionFloor
from rl_service.config import NavrlConfig
from rl_service.net.envelope import AuthError, FleetAuth
from rl_service.net.keys import ROLE_INFER, ROLE_LEARNER, Keys
from rl_service.net.membership import Announcer, Membership
from rl_service.net.messages import (
    InferenceReply,
    MessageError,
    StatusRecord,
    WeightChunk,
    decode,
    encode,
)
from rl_service.net.signing import learner_verifier
from rl_service.net.transport import (
    open_payload,
    open_session,
    put_message,
    reply_message,
    subscribe,
)
from rl_service.policy import is_hf, load_any, prepare_for_rl
from rl_service.runtime.ratelog import RateLimitedLog
from rl_service.runtime.startlog import log_start

__all__ = ["ServerArgs", "WeightInbox", "main"]


_CHUNK_SLACK = 2**20  # bytes a weight chunk's message may carry beyond its data
SWAP_DELAY_ENV = "NAVRL_INFER_SWAP_DELAY_S"  # a slow swap, for tests (InferenceService)


def _swap_delay_s() -> float:
    """``$NAVRL_INFER_SWAP_DELAY_S`` as seconds >= 0 (unset or empty: 0)."""
    raw = os.environ.get(SWAP_DELAY_ENV, "").strip()
    try:
        delay = float(raw) if raw else 0.0
    except ValueError:
        delay = -1.0
    if not delay >= 0:
        raise ValueError(f"${SWAP_DELAY_ENV}: expected seconds >= 0, got {raw!r}")
    return delay


@dataclass(frozen=True)
class ServerArgs:
    """Process arguments: its id, the checkpoint it serves, and where it connects."""

    server_id: str
    checkpoint: str
    connect: tuple[str, ...] = ()
    status_every_s: float = 2.0
    floor_file: str = ""  # where the version floor is kept across restarts ("": in memory)


class WeightInbox:
    """Raw weight-chunk payloads on their way to verification, bounded in bytes.

    :meth:`put` (the subscriber callback) refuses a payload larger than ``max_item_bytes``
    at once, waits up to ``wait_s`` for room when the inbox holds ``max_bytes`` (holding a
    publisher with congestion control BLOCK back), and drops the payload after that; the
    verifier thread takes payloads with :meth:`get`. Thread-safe.

    Args:
        max_bytes: Most unverified bytes held.
        max_item_bytes: Largest payload taken.
        wait_s: Longest :meth:`put` waits for room, seconds.
    """

    def __init__(self, max_bytes: int, max_item_bytes: int, wait_s: float = 2.0) -> None:
        self.max_bytes, self.max_item_bytes, self.wait_s = max_bytes, max_item_bytes, wait_s
        self._items: collections.deque[bytes] = collections.deque()
        self._held = 0
        self._cond = threading.Condition()
        self.oversize = 0  # payloads refused for their size
        self.dropped = 0  # payloads dropped because the inbox stayed full

    @property
    def held_bytes(self) -> int:
        """Unverified bytes waiting."""
        with self._cond:
            return self._held

    def put(self, data: bytes) -> bool:
        """Queue a payload; False if it was refused (too large) or dropped (inbox full)."""
        if len(data) > self.max_item_bytes:
            with self._cond:
                self.oversize += 1
            return False
        with self._cond:
            if not self._cond.wait_for(
                lambda: self._held + len(data) <= self.max_bytes, timeout=self.wait_s
            ):
                self.dropped += 1
                return False
            self._items.append(data)
            self._held += len(data)
            self._cond.notify_all()
            return True

    def get(self, timeout: float) -> bytes | None:
        """The oldest payload, or None after ``timeout`` seconds with none."""
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._items), timeout=timeout):
                return None
            data = self._items.popleft()
            self._held -= len(data)
            self._cond.notify_all()
            return data


def main(cfg: NavrlConfig, args: ServerArgs, stop: threading.Event | None = None) -> int:
    """Serve until SIGINT / SIGTERM (or ``stop`` is set); returns the exit status."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    auth = FleetAuth.from_config(cfg.transport, f"{ROLE_INFER}/{args.server_id}")
    learner_key = learner_verifier(cfg.transport, "inference server")  # weights: its signature
    limits = ServiceLimits.from_config(cfg.inference)
    # Either backend, from what the checkpoint is; with LoRA the same base as the learner's.
    policy = prepare_for_rl(load_any(args.checkpoint, cfg), cfg)
    sim_hw = (cfg.sim.image_height, cfg.sim.image_width)
    if is_hf(policy) and tuple(policy.frame_shape[:2]) != sim_hw:  # every request would fail
        raise ValueError(
            f"sim.image_height x image_width: expected {policy.frame_shape[0]} x "
            f"{policy.frame_shape[1]} (policy.hf.image_size of {args.checkpoint}), got "
            f"{sim_hw[0]} x {sim_hw[1]}; the server admits only frames of the policy's size"
        )
    log = RateLimitedLog(
        lambda line: print(f"navrl infer-server {args.server_id}: {line}", file=sys.stderr)
    )  # refused requests and weights: one line per reason per 10 s, the rest counted
    service = InferenceService(
        policy,
        learner_key,
        cfg.inference.cache_timeout_s,
        temperature=cfg.inference.temperature,
        limits=limits,
        log=log,
        floor=VersionFloor(policy.policy_version, args.floor_file or None),
        swap_delay_s=_swap_delay_s(),
    )
    queries: queue.Queue = queue.Queue(maxsize=cfg.inference.max_queued_requests)
    item_bytes = limits.max_weight_chunk_bytes + _CHUNK_SLACK
    inbox = WeightInbox(4 * item_bytes, item_bytes)
    done = threading.Event()  # the verifier thread's own stop: set however main ends
    verifier = threading.Thread(
        target=_verify_chunks, args=(service, inbox, done), name="weights", daemon=True
    )
    verifier.start()
    try:
        _serve(cfg, args, service, inbox, queries, stop, auth)
    finally:
        done.set()
        verifier.join(timeout=5.0)
    return 0


def _serve(
    cfg: NavrlConfig,
    args: ServerArgs,
    service: InferenceService,
    inbox: WeightInbox,
    queries: queue.Queue,
    stop: threading.Event,
    auth: FleetAuth | None,
) -> None:
    """The session and the batch loop of :func:`main`, until ``stop`` is set."""
    keys = Keys(cfg.transport.namespace)
    connect = args.connect or cfg.transport.connect
    learners = Membership(
        keys,
        ROLE_LEARNER,
        cfg.transport.member_timeout_s,
        log=lambda line: print(f"navrl infer-server {args.server_id}: {line}", file=sys.stderr),
    )

    busy = [0]  # requests refused because the queue was full

    def on_query(q) -> None:  # opened here, so only verified requests are queued
        try:
            opened = open_payload(auth, str(q.key_expr), _payload(q))
        except AuthError as exc:
            service.log("unopened query", f"dropped a query that did not open: {exc}"[:300])
            q.drop()  # counted on auth.stats; no reply to a message that is not ours
            return
        try:
            queries.put_nowait((q, opened))
        except queue.Full:  # past capacity: a clear refusal now, never an unbounded wait
            busy[0] += 1
            text = (
                f"server busy: {queries.maxsize} requests already wait "
                "(inference.max_queued_requests); retry later or add inference servers"
            )
            service.log("server busy", f"refused a request of {opened.sender}: {text}")
            parsed = service.parse(opened.body)  # its id, so the refusal reaches its worker
            rid = parsed.request.request_id if parsed.request else parsed.worker_id
            with q:
                reply = InferenceReply.failure(rid or "unknown", text)
                reply_message(q, opened, encode(reply), auth)

    with open_session(cfg.transport, mode="client", connect=connect, listen=[]) as session:
        session.declare_queryable(keys.infer(args.server_id), on_query)
        subscribe(session, keys.weights(), auth, lambda o: inbox.put(o.body))
        learners.attach(session, auth)
        announcer = Announcer(
            session,
            keys,
            auth,
            ROLE_INFER,
            args.server_id,
            cfg.transport.announce_every_s,
            lambda: (service.served_run, service.served_epoch, service.policy.policy_version),
        )
        log_start(
            "infer-server", args.server_id, cfg, connect, checkpoint=args.checkpoint,
            policy_version=service.policy.policy_version, max_batch=cfg.inference.max_batch,
        )  # fmt: skip
        seq, last_status = 0, 0.0
        max_wait = cfg.inference.max_wait_ms / 1000.0
        max_batch = cfg.inference.max_batch
        held: tuple | None = None  # (query, opened, parsed) left for the next window
        with announcer:
            while not stop.is_set():
                current = _current_learner(learners)
                if current is not None:
                    service.follow(*current)
                if service.apply_pending_weights():
                    last_status = 0.0  # report the new version at once
                    announcer.poke()
                if held is not None:
                    first, held = held, None
                else:
                    try:
                        q, opened = queries.get(timeout=0.2)
                        first = (q, opened, service.parse(opened.body))  # decoded once
                    except queue.Empty:
                        first = None
                if first is not None:
                    window, held = _collect(first, queries, service, max_batch, max_wait)
                    replies = service.handle([p for _, _, p in window])
                    for (q, opened, _), reply in zip(window, replies, strict=True):
                        with q:
                            reply_message(q, opened, reply, auth)
                now = time.monotonic()
                if now - last_status >= args.status_every_s:
                    seq += 1
                    last_status = now
                    put_message(
                        session,
                        keys.status(ROLE_INFER, args.server_id),
                        _status(
                            service,
                            inbox,
                            args.server_id,
                            seq,
                            auth,
                            learners,
                            busy[0],
                            queries.qsize(),
                        ),  # fmt: skip
                        auth,
                    )
        if held is not None:  # a query left for a window that never came
            with held[0] as q:
                reply_message(q, held[1], service.handle([held[2]])[0], auth)


def _current_learner(learners: Membership) -> tuple[str, int] | None:
    """(run, epoch) of the announced learner (the newest epoch if several), None if none."""
    anns = [a for p in learners.members() if (a := learners.announcement(p)) is not None]
    anns = [a for a in anns if a.run_id]
    if not anns:
        return None
    newest = max(anns, key=lambda a: a.epoch)
    return newest.run_id, newest.epoch


def _collect(
    first, queries: queue.Queue, service: InferenceService, max_batch: int, max_wait: float
):
    """One batch window from its first (query, opened, parsed): returns (window, held).

    Waits up to ``max_wait`` s for the workers whose episodes are under way (so their
    requests share one forward pass), then takes whatever else is waiting, up to
    ``max_batch`` episodes; a request that would overfill the window is held for the next.
    """
    window = [first]
    episodes = first[2].episodes
    expected = service.expected_workers()
    expected.discard(first[2].worker_id)
    deadline = time.monotonic() + max_wait
    while episodes < max_batch:
        left = deadline - time.monotonic()
        try:
            q = queries.get(timeout=left) if expected and left > 0 else queries.get_nowait()
        except queue.Empty:
            if expected and left > 0:
                continue
            break
        q, opened = q
        item = (q, opened, service.parse(opened.body))  # each request decoded once
        if episodes + item[2].episodes > max_batch:
            return window, item  # would overfill this window: the first of the next
        window.append(item)
        episodes += item[2].episodes
        expected.discard(item[2].worker_id)
    return window, None


def _payload(query) -> bytes:
    return bytes(query.payload.to_bytes()) if query.payload is not None else b""


def _verify_chunks(service: InferenceService, inbox: WeightInbox, stop: threading.Event) -> None:
    """The verifier thread: decode each waiting chunk and offer it (its MAC is checked there)."""
    while not stop.is_set():
        data = inbox.get(timeout=0.2)
        if data is None:
            continue
        try:
            chunk = decode(data, WeightChunk)
        except MessageError as exc:
            service.reject_weights(f"bad weight chunk: {exc}")
            continue
        try:
            service.offer_weights(chunk)
        except Exception as exc:  # noqa: BLE001 - the verifier thread must not die
            service.reject_weights(f"weight chunk failed: {type(exc).__name__}: {exc}")


def _status(
    service: InferenceService,
    inbox: WeightInbox,
    server_id: str,
    seq: int,
    auth: FleetAuth | None,
    learners: Membership,
    busy: int = 0,
    queued: int = 0,
) -> StatusRecord:
    s = service.stats
    sizes = s.batch_sizes[-200:]
    target = service.target or ("", 0)
    return StatusRecord(
        role=ROLE_INFER,
        process_id=server_id,
        seq=seq,
        time=time.time(),
        metrics={
            "policy_version": service.policy.policy_version,
            "run_id": service.served_run,
            "epoch": service.served_epoch,
            "following_run": target[0],
            "following_epoch": target[1],
            "weight_stale": s.weight_stale,
            "weight_below_floor": s.weight_below_floor,
            "weights_digest": service.weights_digest,
            "vision_unchanged": s.vision_unchanged,
            "version_floor": service.floor.served[2] if service.floor.served else -1,
            "busy_refusals": busy,
            "queued_requests": queued,
            "frames_reencoded": s.frames_reencoded,
            "learners": len(learners.members()),
            "membership_entries": learners.table_entries,
            "replay_guard_entries": auth.replay_entries if auth is not None else 0,
            **(auth.stats.metrics() if auth is not None else {}),
            "requests": s.requests,
            "decisions": s.decisions,
            "batches": s.batches,
            "errors": s.errors,
            "refused": s.refused,
            "batch_retries": s.batch_retries,
            "weight_updates": s.weight_updates,
            "weight_rejections": s.weight_rejections + inbox.oversize,
            "weight_load_errors": s.weight_load_errors,
            "weight_drops": inbox.dropped,
            "weight_evictions": service.weight_evictions,
            "mean_batch": float(sum(sizes) / len(sizes)) if sizes else 0.0,
            "p50_batch": float(sorted(sizes)[len(sizes) // 2]) if sizes else 0.0,
            "max_batch": float(max(sizes)) if sizes else 0.0,
            "cached_episodes": len(service.cache.entries),
            "last_error": s.last_error,
        },
    )
