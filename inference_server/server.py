"""``navrl infer-server``: the inference service on a zenoh queryable.

Zenoh callbacks only enqueue; the main loop takes the first waiting query, keeps collecting
until ``inference.max_batch`` episodes or ``inference.max_wait_ms`` have passed, serves the
window in one batch, replies to every query (and drops it), applies verified weights between
batches, and publishes status. SIGINT / SIGTERM stop it cleanly.

Offers:
    main, ServerArgs.
"""

from __future__ import annotations

import os
import queue
import signal
import threading
import time
from dataclasses import dataclass

from inference_server.service import InferenceService
from rl_service.config import NavrlConfig
from rl_service.keys import ROLE_INFER, Keys
from rl_service.messages import MessageError, StatusRecord, WeightChunk, decode
from rl_service.policy import load_policy
from rl_service.transport import open_session, put_message

__all__ = ["ServerArgs", "main"]


@dataclass(frozen=True)
class ServerArgs:
    """Process arguments: its id, the checkpoint it serves, and where it connects."""

    server_id: str
    checkpoint: str
    connect: tuple[str, ...] = ()
    status_every_s: float = 2.0


def main(cfg: NavrlConfig, args: ServerArgs, stop: threading.Event | None = None) -> int:
    """Serve until SIGINT / SIGTERM (or ``stop`` is set); returns the exit status."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    key = os.environ.get(cfg.transport.shared_key_env, "").encode() or None
    service = InferenceService(
        load_policy(args.checkpoint),
        key,
        cfg.inference.cache_timeout_s,
        temperature=cfg.inference.temperature,
    )
    keys = Keys(cfg.transport.namespace)
    queries: queue.Queue = queue.Queue()
    chunks: queue.Queue = queue.Queue()
    connect = args.connect or cfg.transport.connect
    with open_session(cfg.transport, mode="client", connect=connect, listen=[]) as session:
        session.declare_queryable(keys.infer(args.server_id), queries.put)
        session.declare_subscriber(
            keys.weights(), lambda s: chunks.put(bytes(s.payload.to_bytes()))
        )
        token = session.liveliness().declare_token(keys.alive(ROLE_INFER, args.server_id))
        seq, last_status = 0, 0.0
        max_wait = cfg.inference.max_wait_ms / 1000.0
        while not stop.is_set():
            _take_weights(service, chunks)
            if service.apply_pending_weights():
                last_status = 0.0  # report the new version at once
            try:
                first = queries.get(timeout=0.2)
            except queue.Empty:
                first = None
            if first is not None:
                # Batch window: wait (up to max_wait) for the other workers whose episodes are
                # under way, so their requests share one forward pass.
                window = [first]
                parsed = [service.parse(_payload(first))]  # each request decoded once
                episodes = _episodes(first)
                expected = service.expected_workers()
                expected.discard(parsed[0].worker_id)
                deadline = time.monotonic() + max_wait
                while episodes < cfg.inference.max_batch and expected:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    try:
                        q = queries.get(timeout=left)
                    except queue.Empty:
                        break
                    window.append(q)
                    parsed.append(service.parse(_payload(q)))
                    episodes += _episodes(q)
                    expected.discard(parsed[-1].worker_id)
                while episodes < cfg.inference.max_batch:  # and whatever else is waiting
                    try:
                        q = queries.get_nowait()
                    except queue.Empty:
                        break
                    window.append(q)
                    parsed.append(service.parse(_payload(q)))
                    episodes += _episodes(q)
                for q, reply in zip(window, service.handle(parsed), strict=True):
                    with q:
                        q.reply(q.key_expr, reply)
            now = time.monotonic()
            if now - last_status >= args.status_every_s:
                seq += 1
                last_status = now
                put_message(
                    session,
                    keys.status(ROLE_INFER, args.server_id),
                    _status(service, args.server_id, seq),
                )
        token.undeclare()
    return 0


def _payload(query) -> bytes:
    return bytes(query.payload.to_bytes()) if query.payload is not None else b""


def _episodes(query) -> int:
    """Rough episode count of a waiting query (payload bytes / a 96x96 frame), at least 1."""
    n = len(query.payload.to_bytes()) if query.payload is not None else 0
    return max(1, n // (96 * 96 * 3))


def _take_weights(service: InferenceService, chunks: queue.Queue) -> None:
    while True:
        try:
            data = chunks.get_nowait()
        except queue.Empty:
            return
        try:
            service.offer_weights(decode(data, WeightChunk))
        except MessageError as exc:
            service.stats.weight_rejections += 1
            service.stats.last_error = f"bad weight chunk: {exc}"


def _status(service: InferenceService, server_id: str, seq: int) -> StatusRecord:
    s = service.stats
    sizes = s.batch_sizes[-200:]
    return StatusRecord(
        role=ROLE_INFER,
        process_id=server_id,
        seq=seq,
        time=time.time(),
        metrics={
            "policy_version": service.policy.policy_version,
            "requests": s.requests,
            "decisions": s.decisions,
            "batches": s.batches,
            "errors": s.errors,
            "weight_updates": s.weight_updates,
            "weight_rejections": s.weight_rejections,
            "mean_batch": float(sum(sizes) / len(sizes)) if sizes else 0.0,
            "p50_batch": float(sorted(sizes)[len(sizes) // 2]) if sizes else 0.0,
            "max_batch": float(max(sizes)) if sizes else 0.0,
            "cached_episodes": len(service.cache.entries),
            "last_error": s.last_error,
        },
    )
