"""Fleet membership: a liveliness token and a signed announcement, never a token alone.

Every process declares ``<ns>/alive/<role>/<id>`` and, from a background thread, publishes
a sealed :class:`~rl_service.net.messages.Announcement` on ``<ns>/announce/<role>/<id>`` every
``transport.announce_every_s`` (:class:`Announcer`). A :class:`Membership` of a role counts
a process as a member while its token is alive AND an announcement of it arrived since the
token appeared and within ``transport.member_timeout_s``. So a fake liveliness token (no
fleet key, hence no announcement) never makes a member, a token that vanishes ends the
membership at once, and a real process that died while a fake token keeps its key alive
stops being a member when its announcements stop. Times are the receiver's own clock.

Offers:
    Announcer, Membership.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import zenoh

from rl_service.net.envelope import FleetAuth, Opened
from rl_service.net.keys import Keys
from rl_service.net.messages import Announcement, MessageError, decode
from rl_service.net.transport import put_message, subscribe

__all__ = ["Announcer", "Membership"]


class Membership:
    """The announced, live processes of one role.

    Usage::

        servers = Membership(keys, ROLE_INFER, cfg.transport.member_timeout_s)
        servers.attach(session, auth)      # liveliness and announcement subscribers
        servers.members()                  # -> {"s0", ...}

    Thread-safe (zenoh callbacks feed it; any thread reads it).

    Args:
        keys: The deployment's keys.
        role: The role watched.
        timeout_s: An announcement older than this no longer counts, seconds.
        clock: Seconds of a monotonic clock.
        log: Called with one line per change seen by :meth:`members` (``"sim_worker w0
            joined"``, ``"sim_worker w0 left"``): the process's log of its joins.
    """

    def __init__(
        self,
        keys: Keys,
        role: str,
        timeout_s: float,
        clock: Callable[[], float] = time.monotonic,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.keys, self.role, self.timeout_s, self.clock = keys, role, timeout_s, clock
        self.log = log
        self._seen: set[str] = set()  # the members of the last call, for log
        self._tokens: dict[str, float] = {}  # process id -> when its token appeared
        self._announced: dict[str, tuple[Announcement, float]] = {}  # id -> (last, arrival)
        self._boot: dict[str, int] = {}  # id -> boot of the envelope of its last announcement
        self._gen: dict[str, int] = {}  # id -> changes when its token reappears or it reboots
        self._next_gen = 0
        self._lock = threading.Lock()
        self.refused = 0  # announcements that opened but did not match their key or sender
        self.last_refusal = ""

    def attach(self, session: zenoh.Session, auth: FleetAuth | None) -> None:
        """Declare the liveliness subscriber (with history) and the announcement subscriber."""
        session.liveliness().declare_subscriber(
            self.keys.alive_all(self.role), self._on_token_sample, history=True
        )
        subscribe(session, self.keys.announce_all(self.role), auth, self.on_announcement)

    def _on_token_sample(self, sample) -> None:
        try:
            _, pid = self.keys.parse_alive(str(sample.key_expr))
        except ValueError:
            return
        self.on_token(pid, sample.kind == zenoh.SampleKind.PUT)

    def on_token(self, process_id: str, alive: bool) -> None:
        """A liveliness token appeared (``alive``) or vanished."""
        with self._lock:
            self._announced.pop(process_id, None)  # a member again only once it announces
            self._bump(process_id)
            if alive:
                self._tokens[process_id] = self.clock()
            else:
                self._tokens.pop(process_id, None)

    def _bump(self, process_id: str) -> None:
        self._next_gen += 1
        self._gen[process_id] = self._next_gen

    def on_announcement(self, opened: Opened) -> None:
        """An announcement that opened: kept if it names its own key and sender."""
        try:
            role, pid = self.keys.parse_announce(opened.key_expr)
            ann = decode(opened.body, Announcement)
            if (ann.role, ann.process_id) != (role, pid) or role != self.role:
                raise MessageError(
                    "process_id", f"expected {role}/{pid} as in its key, got {ann.role}/"
                    f"{ann.process_id}",
                )  # fmt: skip
            if opened.sender and opened.sender != f"{role}/{pid}":
                raise MessageError(
                    "sender", f"expected the envelope of {role}/{pid}, got {opened.sender}"
                )
        except (ValueError, MessageError) as exc:
            with self._lock:
                self.refused += 1
                self.last_refusal = f"announcement on {opened.key_expr}: {exc}"[:300]
            return
        with self._lock:
            if self._boot.get(pid, opened.boot) != opened.boot:
                self._bump(pid)  # the same id, another process start: its queue is gone
            self._boot[pid] = opened.boot
            self._announced[pid] = (ann, self.clock())

    def members(self) -> set[str]:
        """Processes with a live token and a fresh announcement since it appeared."""
        now = self.clock()
        with self._lock:
            live = {
                pid
                for pid, since in self._tokens.items()
                if pid in self._announced
                and self._announced[pid][1] >= since
                and now - self._announced[pid][1] <= self.timeout_s
            }
            joined, left = sorted(live - self._seen), sorted(self._seen - live)
            self._seen = live
        if self.log is not None:
            for pid in joined:
                self.log(f"{self.role} {pid} joined")
            for pid in left:
                self.log(f"{self.role} {pid} left")
        return live

    @property
    def table_entries(self) -> int:
        """Entries of every table this view keeps (tokens, announcements, boots, generations)."""
        with self._lock:
            return len(self._tokens) + len(self._announced) + len(self._boot) + len(self._gen)

    def generations(self) -> dict[str, int]:
        """Each member's generation: it changes when the member restarts (token or boot)."""
        members = self.members()
        with self._lock:
            return {pid: self._gen.get(pid, 0) for pid in members}

    def announcement(self, process_id: str) -> Announcement | None:
        """The last announcement of a member (None for a process that is no member)."""
        if process_id not in self.members():
            return None
        with self._lock:
            return self._announced[process_id][0]

    @property
    def unannounced(self) -> int:
        """Live tokens of processes that are no members (fakes, or not announced yet)."""
        members = self.members()
        with self._lock:
            return len(set(self._tokens) - members)


class Announcer:
    """Declares a process's liveliness token and announces it periodically (a daemon thread).

    Usage::

        with Announcer(session, keys, auth, ROLE_SIM_WORKER, "w0", 1.0):
            ...  # the process's work; announcements go on while it is busy

    Args:
        session: The process's session.
        keys: The deployment's keys.
        auth: The process's auth (None with authentication off).
        role: Its role.
        process_id: Its id.
        every_s: The period, seconds.
        state: Returns the (run id, epoch, policy version) to announce; (``""``, 0, 0) when
            not given.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        auth: FleetAuth | None,
        role: str,
        process_id: str,
        every_s: float,
        state: Callable[[], tuple[str, int, int]] | None = None,
    ) -> None:
        self.session, self.keys, self.auth = session, keys, auth
        self.role, self.process_id, self.every_s = role, process_id, every_s
        self.state = state or (lambda: ("", 0, 0))
        self._stop = threading.Event()
        self._now = threading.Event()
        self._thread: threading.Thread | None = None
        self._token = None

    def announce(self) -> None:
        """Publish one announcement now (from the calling thread)."""
        run_id, epoch, version = self.state()
        put_message(
            self.session,
            self.keys.announce(self.role, self.process_id),
            Announcement(self.role, self.process_id, run_id, epoch, version),
            self.auth,
        )

    def poke(self) -> None:
        """Have the thread announce at once (the state changed)."""
        self._now.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.announce()
            except Exception:  # noqa: BLE001 - a closing session; the next round retries
                pass
            self._now.wait(self.every_s)
            self._now.clear()

    def __enter__(self) -> Announcer:
        self._token = self.session.liveliness().declare_token(
            self.keys.alive(self.role, self.process_id)
        )
        self._thread = threading.Thread(target=self._run, name="announce", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._now.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._token is not None:
            self._token.undeclare()
