"""Membership: a live token and a fresh signed announcement, never a token alone."""

import time

import pytest

from rl_service.config import load_config
from rl_service.net.envelope import FleetAuth, Opened
from rl_service.net.keys import ROLE_INFER, ROLE_SIM_WORKER, Keys
from rl_service.net.membership import Announcer, Membership
from rl_service.net.messages import Announcement, encode
from rl_service.net.transport import free_port, open_session

KEYS = Keys("ns")


class Clock:
    t = 100.0

    def __call__(self) -> float:
        return self.t


def _ann(pid: str, role=ROLE_SIM_WORKER, boot=1, sender=None, body_pid=None) -> Opened:
    body = encode(Announcement(role, body_pid or pid, "run", 0, 0))
    who = f"{role}/{pid}" if sender is None else sender
    return Opened(KEYS.announce(role, pid), who, boot, 1, 0.0, b"", body)


def test_a_token_alone_is_no_member_and_an_announcement_alone_neither():
    clock = Clock()
    m = Membership(KEYS, ROLE_SIM_WORKER, timeout_s=5.0, clock=clock)
    m.on_token("fake", True)
    assert m.members() == set() and m.unannounced == 1
    m.on_announcement(_ann("ghost"))  # announced, but no token
    assert m.members() == set()
    m.on_token("w0", True)
    clock.t += 0.1
    m.on_announcement(_ann("w0"))
    assert m.members() == {"w0"} and m.announcement("w0").run_id == "run"
    assert m.announcement("fake") is None


def test_membership_ends_with_the_token_or_when_announcements_stop():
    clock = Clock()
    m = Membership(KEYS, ROLE_SIM_WORKER, timeout_s=5.0, clock=clock)
    for pid in ("w0", "w1"):
        m.on_token(pid, True)
        m.on_announcement(_ann(pid))
    assert m.members() == {"w0", "w1"}
    m.on_token("w0", False)  # at once
    assert m.members() == {"w1"}
    m.on_token("w0", True)  # back (or a fake token on its key): a member once it announces
    assert m.members() == {"w1"}
    clock.t += 5.1  # w1 stopped announcing (died while a fake token keeps its key alive)
    assert m.members() == set()
    m.on_announcement(_ann("w0"))
    assert m.members() == {"w0"}


def test_announcements_that_name_another_process_are_refused():
    m = Membership(KEYS, ROLE_SIM_WORKER, timeout_s=5.0, clock=Clock())
    m.on_token("w0", True)
    m.on_announcement(_ann("w0", sender="sim_worker/w9"))  # sealed by another process
    assert "w9" in m.last_refusal
    m.on_announcement(_ann("w0", body_pid="w9"))  # its body names another process
    assert "w9" in m.last_refusal
    m.on_announcement(Opened(KEYS.announce("sim_worker", "w0"), "sim_worker/w0", 1, 1, 0, b"", b""))
    assert m.members() == set() and m.refused == 3 and "msgpack" in m.last_refusal


def test_a_restart_under_the_same_id_changes_the_generation():
    m = Membership(KEYS, ROLE_SIM_WORKER, timeout_s=5.0, clock=Clock())
    m.on_token("w0", True)
    m.on_announcement(_ann("w0", boot=1))
    g0 = m.generations()["w0"]
    m.on_announcement(_ann("w0", boot=1))
    assert m.generations()["w0"] == g0
    m.on_announcement(_ann("w0", boot=2))  # a new process start behind the same token
    assert m.generations()["w0"] != g0


@pytest.fixture()
def router():
    cfg = load_config(None, ["transport.announce_every_s=0.1", "transport.member_timeout_s=1"])
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(cfg.transport, mode="router", listen=[ep], connect=[]):
        yield cfg, ep


def test_over_zenoh_only_the_announcing_process_becomes_a_member(router, monkeypatch):
    cfg, ep = router
    monkeypatch.setenv(cfg.transport.shared_key_env, "k")
    t = cfg.transport
    with (
        open_session(t, mode="client", connect=[ep], listen=[]) as watcher,
        open_session(t, mode="client", connect=[ep], listen=[]) as real,
        open_session(t, mode="client", connect=[ep], listen=[]) as attacker,
    ):
        m = Membership(KEYS, ROLE_INFER, t.member_timeout_s)
        m.attach(watcher, FleetAuth.from_config(t, "learner/l0"))
        fake = attacker.liveliness().declare_token(KEYS.alive(ROLE_INFER, "fake"))
        # a signed announcement under another key does not open either
        attacker.put(KEYS.announce(ROLE_INFER, "fake"), FleetAuth(b"x", "ns", "i/f").seal("k", b""))
        with Announcer(real, KEYS, FleetAuth.from_config(t, "infer_server/s0"), ROLE_INFER, "s0",
                       t.announce_every_s, lambda: ("r", 2, 7)):  # fmt: skip
            deadline = time.monotonic() + 20
            while m.members() != {"s0"} and time.monotonic() < deadline:
                time.sleep(0.05)
            assert m.members() == {"s0"} and m.unannounced == 1
            ann = m.announcement("s0")
            assert (ann.run_id, ann.epoch, ann.policy_version) == ("r", 2, 7)
        deadline = time.monotonic() + 20
        while m.members() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert m.members() == set()
        fake.undeclare()


def test_joins_and_departures_are_logged_once_each():
    clock, lines = Clock(), []
    m = Membership(KEYS, ROLE_SIM_WORKER, timeout_s=5.0, clock=clock, log=lines.append)
    m.on_token("w0", True)
    m.members()
    assert lines == []  # a token alone: no join
    m.on_announcement(_ann("w0"))
    m.members(), m.members()
    assert lines == ["sim_worker w0 joined"]
    clock.t += 5.1  # announcements stopped
    m.members(), m.members()
    assert lines == ["sim_worker w0 joined", "sim_worker w0 left"]
