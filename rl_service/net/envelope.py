r"""The authenticated envelope every fleet message travels in, and its replay guard.

A message's msgpack bytes (the *body*, :mod:`rl_service.net.messages`) are sealed under the fleet
key before they are put on a zenoh key, and opened (MAC, clock window, replay) before
anything of the body is decoded. The layout, byte by byte (integers big-endian)::

    offset     size  field
    0          4     magic b"NVE1"
    4          32    mac: HMAC-SHA256 under the envelope key (below)
    36         1     n: length of the sender id, 1..255
    37         n     sender id, UTF-8, "<role>/<process id>"
    37+n       8     boot: a random 64-bit id of the sender's process start
    45+n       8     seq: 1, 2, 3 ... per boot, one per sealed message
    53+n       8     time_ns: the sender's unix time when sealed, nanoseconds
    61+n       ...   body

The envelope key is ``HMAC-SHA256(fleet key, b"navrl envelope key v1")`` (so it differs from
the key that signs weight chunks), and the MAC covers, in this order::

    b"navrl envelope v1\x00" | u16 len + run id | u16 len + key expression
        | u16 len + bound_to | bytes 36.. (sender id, boot, seq, time_ns, body)

``run id`` is ``transport.run_id`` (the namespace when empty): messages of another run, even
under the same key, do not open. ``bound_to`` is empty except for the reply to a query,
which is bound to the MAC of its request, so a reply cannot be replayed to another request.

Opening refuses, in this order: bytes that are not an envelope (``unsigned``, ``malformed``);
a MAC that does not match (``mac``); a ``time_ns`` more than ``transport.replay_window_s``
from the receiver's clock, or sealed before the receiver started (``stale``); a (sender,
boot, seq) already accepted (``replay``). Only a message whose MAC checked touches the
replay state, so forgeries cannot fill it. Each refusal is counted by reason in
:class:`AuthStats`, which every process reports on its status.

Offers:
    FleetAuth: one process's sealer and opener (``seal``, ``open``, ``from_config``).
    Opened: what ``open`` returns. AuthError: a refused envelope (a MessageError).
    AuthStats: the refusal counters. ReplayGuard: the per-sender sequence windows.
    fleet_key: the fleet key from the environment. REFUSAL_REASONS, MAGIC, MAC_LEN.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import struct
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

from rl_service.net.specs import MessageError
from rl_service.net.wire import MAX_PAYLOAD_BYTES

__all__ = [
    "MAC_LEN",
    "MAGIC",
    "REFUSAL_REASONS",
    "AuthError",
    "AuthStats",
    "FleetAuth",
    "Opened",
    "ReplayGuard",
    "fleet_key",
]

MAGIC = b"NVE1"
MAC_LEN = 32
_MAC_TAG = b"navrl envelope v1\x00"
_KEY_TAG = b"navrl envelope key v1"
_TAIL = struct.Struct(">QQQ")  # boot, seq, time_ns
_HEAD = len(MAGIC) + MAC_LEN  # 36: where the signed header starts
REFUSAL_REASONS = ("unsigned", "malformed", "mac", "stale", "replay", "sender")
_START_SKEW_S = 1.0  # a receiver takes messages sealed up to this long before it started


class AuthError(MessageError):
    """An envelope that was refused; ``reason`` is one of :data:`REFUSAL_REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__("envelope", detail)
        self.reason = reason

    def __reduce__(self) -> tuple:
        return type(self), (self.reason, self.detail)


@dataclass
class AuthStats:
    """Envelopes opened and refused by reason (thread-safe through :class:`FleetAuth`)."""

    opened: int = 0
    refused: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REFUSAL_REASONS, 0))
    last_refusal: str = ""

    @property
    def refused_total(self) -> int:
        """All refusals."""
        return sum(self.refused.values())

    def metrics(self) -> dict[str, int | str]:
        """Flat status metrics: ``auth_refused``, ``auth_refused_<reason>``, the last one."""
        out: dict[str, int | str] = {"auth_refused": self.refused_total}
        out.update({f"auth_refused_{k}": v for k, v in self.refused.items()})
        out["auth_last_refusal"] = self.last_refusal
        return out


@dataclass(frozen=True)
class Opened:
    """An envelope that opened: its authenticated header and the body to decode.

    Attributes:
        key_expr: The key it arrived on (covered by the MAC).
        sender: ``"<role>/<process id>"`` of the sealing process.
        boot: Random id of the sender's process start.
        seq: Its sequence number within that boot.
        time: The sender's unix time when sealed, seconds.
        mac: The envelope's MAC (a reply to this message is bound to it).
        body: The message bytes (msgpack), not decoded yet.
    """

    key_expr: str
    sender: str
    boot: int
    seq: int
    time: float
    mac: bytes
    body: bytes

    @property
    def role(self) -> str:
        """The role part of the sender id."""
        return self.sender.partition("/")[0]

    @property
    def process_id(self) -> str:
        """The process-id part of the sender id."""
        return self.sender.partition("/")[2]


@dataclass
class _Window:
    """Accepted sequence numbers of one (sender, boot): the highest and a bitmap below it."""

    high: int = 0
    seen: int = 0  # bit i set: seq high - i accepted
    last_time: float = 0.0  # the newest accepted message's sealed time


class ReplayGuard:
    """Refuses a (sender, boot, seq) accepted before, with bounded memory.

    Per (sender, boot) it keeps the highest accepted seq and a ``width``-bit window below it
    (so messages that overtake each other are still accepted once). A seq below the window
    is refused. States whose newest message is older than ``window_s`` are dropped (their
    messages are stale anyway); when more than ``capacity`` are live the least recently used
    goes, and its newest time becomes a floor: an unknown (sender, boot) stamped at or
    before the floor is refused, so eviction never reopens a replay.

    Args:
        window_s: The clock window of :class:`FleetAuth`, seconds.
        capacity: Most (sender, boot) states kept.
        width: Sequence numbers remembered below the highest.
    """

    def __init__(self, window_s: float, capacity: int = 4096, width: int = 1024) -> None:
        self.window_s, self.capacity, self.width = window_s, capacity, width
        self._states: OrderedDict[tuple[str, int], _Window] = OrderedDict()
        self.floor = 0.0

    def __len__(self) -> int:
        return len(self._states)

    def check_and_record(self, sender: str, boot: int, seq: int, sealed: float, now: float) -> bool:
        """True (and recorded) for a new message, False for one accepted before."""
        key = (sender, boot)
        w = self._states.get(key)
        if w is None:
            if sealed <= self.floor:
                return False
            self._sweep(now)
            w = self._states[key] = _Window()
        self._states.move_to_end(key)
        if seq > w.high:
            shift = seq - w.high
            w.seen = ((w.seen << shift) | 1) & ((1 << self.width) - 1) if shift < self.width else 1
            w.high = seq
        else:
            back = w.high - seq
            if back >= self.width or w.seen >> back & 1:
                return False
            w.seen |= 1 << back
        w.last_time = max(w.last_time, sealed)
        return True

    def _sweep(self, now: float) -> None:
        for key in [k for k, w in self._states.items() if w.last_time < now - self.window_s]:
            del self._states[key]
        while len(self._states) >= self.capacity:
            _, old = self._states.popitem(last=False)
            self.floor = max(self.floor, old.last_time)


def fleet_key(env_name: str) -> bytes:
    """The fleet key from environment variable ``env_name``.

    Raises:
        ValueError: The variable is unset or empty (``navrl`` prints it as an error).
    """
    key = os.environ.get(env_name, "").encode()
    if not key:
        raise ValueError(
            f"environment variable {env_name} (the fleet key) is not set: fleet messages are "
            "sealed and checked under it (set transport.authenticate=false only for a "
            "benchmark without authentication)"
        )
    return key


def _lp(b: bytes) -> bytes:
    return struct.pack(">H", len(b)) + b


class FleetAuth:
    """Seals and opens the envelopes of one process (see the module docstring).

    Usage::

        auth = FleetAuth(key, run_id="navrl", sender="sim_worker/w0")
        data = auth.seal(keys.results(), encode(result))
        opened = auth.open(keys.results(), data)  # on the receiving side
        msg = decode(opened.body, RolloutResult)

    Thread-safe.

    Args:
        key: The fleet key (non-empty).
        run_id: Bound into every MAC.
        sender: ``"<role>/<process id>"`` of this process, 1..255 UTF-8 bytes.
        window_s: Largest distance between a message's sealed time and the receiver's clock,
            seconds (both ways: covers clock skew and delivery delay).
        clock: Unix time in seconds (tests pass their own).
        replay_capacity: Senders' states the replay guard keeps.
    """

    def __init__(
        self,
        key: bytes,
        run_id: str,
        sender: str,
        window_s: float = 120.0,
        clock: Callable[[], float] = time.time,
        replay_capacity: int = 4096,
    ) -> None:
        if not key:
            raise ValueError("key: expected a non-empty fleet key, got b''")
        if not run_id:
            raise ValueError("run_id: expected a non-empty run id, got ''")
        sid = sender.encode("utf-8")
        if not 1 <= len(sid) <= 255 or not sender.isprintable():
            raise ValueError(f"sender: expected 1..255 printable UTF-8 bytes, got {sender!r}")
        if not window_s > 0:
            raise ValueError(f"window_s: expected > 0, got {window_s}")
        self._key = hmac.new(key, _KEY_TAG, hashlib.sha256).digest()
        self._run = run_id.encode("utf-8")
        self.sender, self._sid = sender, sid
        self.window_s, self.clock = window_s, clock
        self.boot = secrets.randbits(64)
        self.started = clock()
        self._seq = 0
        self._guard = ReplayGuard(window_s, replay_capacity)
        self._lock = threading.Lock()
        self.stats = AuthStats()

    @property
    def replay_entries(self) -> int:
        """Senders the replay guard holds a window for (bounded by its capacity)."""
        with self._lock:
            return len(self._guard)

    @classmethod
    def from_config(cls, transport, sender: str) -> FleetAuth | None:
        """The process's auth for a ``transport`` config section; None when it is off.

        Raises:
            ValueError: ``transport.authenticate`` is on and the fleet key is not set.
        """
        if not transport.authenticate:
            return None
        return cls(
            fleet_key(transport.shared_key_env),
            transport.run_id or transport.namespace,
            sender,
            transport.replay_window_s,
        )

    def _mac(self, key_expr: str, bound_to: bytes, signed: memoryview) -> bytes:
        h = hmac.new(self._key, digestmod=hashlib.sha256)
        h.update(_MAC_TAG + _lp(self._run) + _lp(key_expr.encode()) + _lp(bound_to))
        h.update(signed)
        return h.digest()

    def seal(self, key_expr: str, body: bytes, bound_to: bytes = b"") -> bytes:
        """The envelope of ``body`` for ``key_expr`` (and, for a reply, its request's MAC)."""
        with self._lock:
            self._seq += 1
            seq = self._seq
        tail = (
            bytes([len(self._sid)])
            + self._sid
            + _TAIL.pack(self.boot, seq, int(self.clock() * 1e9))
        )
        signed = tail + body
        return MAGIC + self._mac(key_expr, bound_to, memoryview(signed)) + signed

    @staticmethod
    def mac_of(data: bytes) -> bytes:
        """The MAC field of an envelope (what a reply to it is bound to)."""
        return bytes(data[len(MAGIC) : _HEAD])

    def open(
        self, key_expr: str, data: bytes, received: float | None = None, bound_to: bytes = b""
    ) -> Opened:
        """Checks an envelope that arrived on ``key_expr``; returns it opened.

        Args:
            key_expr: The key it arrived on.
            data: The envelope bytes.
            received: Unix time of arrival (default now): the clock window is checked
                against it, so a message that waited in a local queue is not made stale.
            bound_to: For a reply, the MAC of the request it answers.

        Raises:
            AuthError: The envelope is refused (it is counted by reason in ``stats``).
        """
        try:
            now = self.clock() if received is None else received
            opened = self._open(key_expr, data, now, bound_to)
        except AuthError as exc:
            with self._lock:
                self.stats.refused[exc.reason] += 1
                self.stats.last_refusal = f"{key_expr}: {exc.reason}: {exc.detail}"[:300]
            raise
        with self._lock:
            self.stats.opened += 1
        return opened

    def _open(self, key_expr: str, data: bytes, now: float, bound_to: bytes) -> Opened:
        view = memoryview(data)
        if len(view) > MAX_PAYLOAD_BYTES + 512:
            raise AuthError("malformed", f"expected <= {MAX_PAYLOAD_BYTES} bytes, got {len(view)}")
        if bytes(view[: len(MAGIC)]) != MAGIC:
            raise AuthError(
                "unsigned",
                f"expected an envelope starting {MAGIC!r}, got {bytes(view[:4])!r} "
                f"({len(view)} bytes)",
            )
        if len(view) < _HEAD + 1:
            raise AuthError("malformed", f"expected a header, got {len(view)} bytes")
        n = view[_HEAD]
        body_at = _HEAD + 1 + n + _TAIL.size
        if n == 0 or len(view) < body_at:
            raise AuthError(
                "malformed",
                f"expected a sender of 1..255 bytes and a header, got {len(view)} bytes",
            )
        mac = bytes(view[len(MAGIC) : _HEAD])
        if not hmac.compare_digest(mac, self._mac(key_expr, bound_to, view[_HEAD:])):
            raise AuthError(
                "mac",
                "expected a MAC under the fleet key over this key, run id and bytes, got "
                "another (a forgery, another fleet's key or run, or a reply to another request)",
            )
        try:
            sender = bytes(view[_HEAD + 1 : _HEAD + 1 + n]).decode("utf-8")
        except UnicodeDecodeError:
            raise AuthError("sender", "expected a UTF-8 sender id") from None
        boot, seq, t_ns = _TAIL.unpack_from(view, _HEAD + 1 + n)
        sealed = t_ns / 1e9
        if abs(now - sealed) > self.window_s:
            raise AuthError(
                "stale",
                f"expected a message sealed within {self.window_s:g} s of now, got one "
                f"{now - sealed:+.1f} s off (by {sender})",
            )
        if sealed < self.started - _START_SKEW_S:
            raise AuthError(
                "stale",
                f"expected a message sealed after this process started, got one "
                f"{self.started - sealed:.1f} s before (by {sender})",
            )
        with self._lock:
            fresh = self._guard.check_and_record(sender, boot, seq, sealed, now)
        if not fresh:
            raise AuthError("replay", f"expected a new message, got seq {seq} of {sender} again")
        return Opened(key_expr, sender, boot, seq, sealed, mac, bytes(view[body_at:]))
