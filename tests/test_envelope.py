"""The authenticated envelope: its byte layout, every refusal, replays and the replay state.

The MAC is recomputed here from the documented layout (not through the module), so the
format a third-party client must speak is pinned by this test.
"""

import hashlib
import hmac
import struct

import pytest

from rl_service.config import load_config
from rl_service.net.envelope import (
    MAGIC,
    AuthError,
    FleetAuth,
    ReplayGuard,
    fleet_key,
)

KEY = b"fleet key"
KEY_EXPR = "navrl/results"


class Clock:
    def __init__(self, t: float = 1_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _pair(run_id="run", clock=None, window_s=120.0):
    clock = clock or Clock()
    return (
        FleetAuth(KEY, run_id, "sim_worker/w0", window_s, clock),
        FleetAuth(KEY, run_id, "learner/l0", window_s, clock),
        clock,
    )


def test_layout_and_mac_match_the_documented_format():
    sender, _, clock = _pair()
    data = sender.seal(KEY_EXPR, b"body bytes")
    assert data[:4] == MAGIC and data[36] == len(b"sim_worker/w0")
    sid_end = 37 + data[36]
    assert data[37:sid_end] == b"sim_worker/w0"
    boot, seq, t_ns = struct.unpack(">QQQ", data[sid_end : sid_end + 24])
    assert boot == sender.boot and seq == 1 and t_ns == int(clock.t * 1e9)
    assert data[sid_end + 24 :] == b"body bytes"
    env_key = hmac.new(KEY, b"navrl envelope key v1", hashlib.sha256).digest()

    def lp(b: bytes) -> bytes:
        return struct.pack(">H", len(b)) + b

    signed = b"navrl envelope v1\x00" + lp(b"run") + lp(KEY_EXPR.encode()) + lp(b"") + data[36:]
    assert data[4:36] == hmac.new(env_key, signed, hashlib.sha256).digest()
    assert sender.seal(KEY_EXPR, b"x")[sid_end : sid_end + 24][8:16] == struct.pack(">Q", 2)


def test_open_returns_the_authenticated_header_and_body():
    sender, receiver, clock = _pair()
    opened = receiver.open(KEY_EXPR, sender.seal(KEY_EXPR, b"hello"))
    assert (opened.sender, opened.role, opened.process_id) == ("sim_worker/w0", "sim_worker", "w0")
    assert opened.body == b"hello" and opened.seq == 1 and opened.time == pytest.approx(clock.t)
    assert receiver.stats.opened == 1 and receiver.stats.refused_total == 0


@pytest.mark.parametrize(
    "what, reason",
    [
        ("unsigned", "unsigned"),
        ("truncated header", "malformed"),
        ("empty sender", "malformed"),
        ("other key", "mac"),
        ("other run", "mac"),
        ("other key expression", "mac"),
        ("body changed", "mac"),
        ("header changed", "mac"),
        ("reply bound to another request", "mac"),
    ],
)
def test_every_forgery_is_refused_with_its_reason(what, reason):
    sender, receiver, clock = _pair()
    good = sender.seal(KEY_EXPR, b"payload")
    data, key_expr, bound = good, KEY_EXPR, b""
    if what == "unsigned":
        data = b"\x88\xa6schema\x03"  # a bare msgpack message
    elif what == "truncated header":
        data = good[:40]
    elif what == "empty sender":
        data = good[:36] + b"\x00" + good[37:]
    elif what == "other key":
        data = FleetAuth(b"another key", "run", "sim_worker/w0", clock=clock).seal(KEY_EXPR, b"p")
    elif what == "other run":
        data = FleetAuth(KEY, "run2", "sim_worker/w0", clock=clock).seal(KEY_EXPR, b"p")
    elif what == "other key expression":
        key_expr = "navrl/failures"
    elif what == "body changed":
        data = good[:-1] + b"X"
    elif what == "header changed":
        data = good[:50] + bytes([good[50] ^ 1]) + good[51:]
    elif what == "reply bound to another request":
        data = sender.seal(KEY_EXPR, b"reply", bound_to=b"\x01" * 32)
        bound = b"\x02" * 32
    with pytest.raises(AuthError) as err:
        receiver.open(key_expr, data, bound_to=bound)
    assert err.value.reason == reason
    assert receiver.stats.refused[reason] == 1 and reason in receiver.stats.last_refusal
    assert receiver.stats.metrics()[f"auth_refused_{reason}"] == 1


def test_any_single_flipped_byte_is_refused():
    sender, receiver, _ = _pair()
    good = sender.seal(KEY_EXPR, b"some body of a message")
    for i in range(len(good)):
        bad = good[:i] + bytes([good[i] ^ 0x40]) + good[i + 1 :]
        with pytest.raises(AuthError):
            receiver.open(KEY_EXPR, bad)
    assert receiver.open(KEY_EXPR, good).body == b"some body of a message"


def test_a_replay_is_refused_and_reordered_messages_open_once():
    sender, receiver, _ = _pair()
    msgs = [sender.seal(KEY_EXPR, bytes([i])) for i in range(5)]
    for i in (0, 3, 1, 4, 2):  # overtaking each other, each opens once
        assert receiver.open(KEY_EXPR, msgs[i]).body == bytes([i])
    for m in msgs:
        with pytest.raises(AuthError, match="again") as err:
            receiver.open(KEY_EXPR, m)
        assert err.value.reason == "replay"
    assert receiver.stats.refused["replay"] == 5


def test_the_clock_window_and_the_receivers_start():
    clock = Clock()
    sender, receiver, _ = _pair(clock=clock, window_s=60.0)
    old = sender.seal(KEY_EXPR, b"old")
    clock.t += 61
    with pytest.raises(AuthError, match="within 60 s") as err:
        receiver.open(KEY_EXPR, old)
    assert err.value.reason == "stale"
    clock.t -= 61
    future = sender.seal(KEY_EXPR, b"x")
    clock.t -= 61  # the receiver's clock behind the sender's by more than the window
    with pytest.raises(AuthError, match="off"):
        receiver.open(KEY_EXPR, future)
    # sealed before the receiver started (a capture replayed to a restarted process)
    clock.t = 2_000_000.0
    captured = sender.seal(KEY_EXPR, b"job")
    clock.t += 30
    fresh = FleetAuth(KEY, "run", "sim_worker/w1", 60.0, clock)
    with pytest.raises(AuthError, match="after this process started"):
        fresh.open(KEY_EXPR, captured)
    assert fresh.open(KEY_EXPR, sender.seal(KEY_EXPR, b"new")).body == b"new"
    # the arrival time counts, not when the queue got to it
    late = sender.seal(KEY_EXPR, b"queued")
    clock.t += 100
    assert receiver.open(KEY_EXPR, late, received=clock.t - 100).body == b"queued"


def test_replay_guard_is_bounded_and_eviction_never_reopens_a_replay():
    guard = ReplayGuard(window_s=100.0, capacity=3, width=8)
    now = 1000.0
    assert guard.check_and_record("a", 1, 5, now, now)
    assert not guard.check_and_record("a", 1, 5, now, now)
    assert guard.check_and_record("a", 1, 20, now, now)  # far ahead: the window slides
    assert not guard.check_and_record("a", 1, 5, now, now)  # below the window: refused
    assert guard.check_and_record("a", 1, 19, now, now)  # within it, new
    for s in ("b", "c", "d"):  # one more sender than the capacity
        assert guard.check_and_record(s, 1, 1, now + 1, now + 1)
    assert len(guard) == 3 and guard.floor == now  # "a" went, its newest time is the floor
    assert not guard.check_and_record("a", 1, 21, now, now + 1)  # unknown now, at the floor
    assert guard.check_and_record("a", 2, 1, now + 2, now + 2)  # a new boot after it: fine
    # states whose messages are all stale are swept without raising the floor
    assert guard.check_and_record("z", 1, 1, now + 500, now + 500)
    assert guard.floor <= now + 1


def test_from_config_reads_the_key_and_is_none_when_off(monkeypatch):
    cfg = load_config(None, ["transport.namespace=lab/run7"])
    monkeypatch.delenv("NAVRL_FLEET_KEY", raising=False)
    with pytest.raises(ValueError, match="NAVRL_FLEET_KEY"):
        FleetAuth.from_config(cfg.transport, "learner/l0")
    with pytest.raises(ValueError, match="not set"):
        fleet_key("NAVRL_FLEET_KEY")
    monkeypatch.setenv("NAVRL_FLEET_KEY", "k")
    auth = FleetAuth.from_config(cfg.transport, "learner/l0")
    other = FleetAuth.from_config(
        load_config(None, ["transport.run_id=exp-2"]).transport, "learner/l0"
    )
    with pytest.raises(AuthError):  # the run id defaults to the namespace: another run
        other.open("k", auth.seal("k", b"x"))
    off = load_config(None, ["transport.authenticate=false"]).transport
    assert FleetAuth.from_config(off, "learner/l0") is None


def test_bad_arguments_say_what_was_expected():
    with pytest.raises(ValueError, match="non-empty fleet key"):
        FleetAuth(b"", "run", "a/b")
    with pytest.raises(ValueError, match="sender"):
        FleetAuth(KEY, "run", "x" * 256)
    with pytest.raises(ValueError, match="run_id"):
        FleetAuth(KEY, "", "a/b")
