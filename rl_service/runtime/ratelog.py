"""Log lines rate-limited per reason: one line per reason per interval, the rest counted.

A process that logs every malformed or refused message lets whoever can reach it fill its
log (and its disk) at the rate of the network. :class:`RateLimitedLog` writes the first
line of a reason at once, then at most one line of that reason per ``every_s`` seconds;
the lines held back in between are counted, and the next line written for that reason
says how many were suppressed. :meth:`RateLimitedLog.flush` writes the counts still held
(at shutdown). The reason is a short fixed string (``"malformed result"``), never text
from the network, so the table of reasons stays bounded (at most ``max_reasons``; past
that, the reasons share one ``"other"`` slot).

Call sequence::

    log = RateLimitedLog(lambda line: print(f"navrl learner: {line}", file=sys.stderr))
    log("malformed result", f"dropped a malformed result from {sender}: {exc}")
    ...
    log.flush()

Offers:
    RateLimitedLog.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

__all__ = ["RateLimitedLog"]


class RateLimitedLog:
    """Writes at most one line per reason per ``every_s`` seconds, counting the rest.

    Thread-safe (zenoh callbacks and the main loop may log the same reason).

    Args:
        write: Writes one line (e.g. to stderr).
        every_s: Shortest time between two lines of one reason, seconds.
        clock: Seconds of a monotonic clock (tests pass their own).
        max_reasons: Most distinct reasons tracked; later ones share ``"other"``.
    """

    def __init__(
        self,
        write: Callable[[str], None],
        every_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
        max_reasons: int = 64,
    ) -> None:
        if not every_s >= 0:
            raise ValueError(f"every_s: expected >= 0 seconds, got {every_s}")
        self.write, self.every_s, self.clock, self.max_reasons = write, every_s, clock, max_reasons
        self._last: dict[str, float] = {}  # reason -> when its last line was written
        self._held: dict[str, int] = {}  # reason -> lines suppressed since
        self.total: dict[str, int] = {}  # reason -> every call, written or not
        self._lock = threading.Lock()

    def __call__(self, reason: str, line: str) -> bool:
        """Log ``line`` under ``reason``; True if it was written, False if counted only."""
        with self._lock:
            if reason not in self._last and len(self._last) >= self.max_reasons:
                reason = "other"
            self.total[reason] = self.total.get(reason, 0) + 1
            now = self.clock()
            last = self._last.get(reason)
            if last is not None and now - last < self.every_s:
                self._held[reason] = self._held.get(reason, 0) + 1
                return False
            self._last[reason] = now
            held = self._held.pop(reason, 0)
        suffix = (
            f" ({held} more {reason} suppressed in the last {self.every_s:g} s)" if held else ""
        )
        self.write(line + suffix)
        return True

    def flush(self) -> None:
        """Write one line per reason with suppressed lines not yet reported."""
        with self._lock:
            held, self._held = self._held, {}
        for reason, n in sorted(held.items()):
            self.write(f"{n} more {reason} suppressed")
