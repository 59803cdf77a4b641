"""Zenoh's access control on loopback: two routers of a two-host fleet, mutual TLS and ACL.

Router A runs ``deploy/zenoh/router_acl.json5`` (through ``deploy/zenoh/zenoh_router.py``,
as a site without ``zenohd`` would); router B, joined to A, is built by
:func:`rl_service.transport.zenoh_config` with ``acl_common_names``. Certificates come
from ``deploy/zenoh/make_certs.sh``: ``hosta`` and ``hostb`` are the fleet's hosts,
``intruder`` has a certificate of the same CA, so TLS lets it in and only the ACL can keep
it off the fleet's keys. Every client is a real zenoh session of this process; the routers
are real processes. Skipped, saying why, without ``openssl`` or where this zenoh build has
no TLS links.
"""

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from rl_service.config import load_config
from rl_service.transport import (
    ACL_MESSAGES,
    access_control_settings,
    free_port,
    open_session,
    zenoh_config,
)

ZENOH_DIR = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"
FLEET = ("hosta", "hostb")

# Router B: `navrl router` settings plus the ACL, as rl_service.transport builds them.
ROUTER_B = """
import signal, sys, threading
from rl_service.config import load_config
from rl_service.transport import open_session
cert, listen, connect = sys.argv[1:4]
cfg = load_config(None, [f"transport.tls_root_ca={cert}/ca.pem",
                         f"transport.tls_certificate={cert}/hostb.pem",
                         f"transport.tls_private_key={cert}/hostb.key"])
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *_: stop.set())
with open_session(cfg.transport, mode="router", listen=[listen], connect=[connect],
                  acl_common_names=["hosta", "hostb"]):
    print("router B listening", flush=True)
    stop.wait()
"""


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make test certificates")
    d = tmp_path_factory.mktemp("acl_certs")
    for host in (*FLEET, "intruder"):
        subprocess.run(["sh", str(ZENOH_DIR / "make_certs.sh"), str(d), host], check=True,
                       capture_output=True)  # fmt: skip
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{free_port()}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    tls = {"listen_certificate": str(d / "hosta.pem"), "listen_private_key": str(d / "hosta.key")}
    c.insert_json5("transport/link/tls", json.dumps(tls))
    try:
        zenoh.open(c).close()
    except zenoh.ZError as exc:
        pytest.skip(f"this zenoh build cannot listen on tls/ endpoints: {exc}")
    return d


def _client(certs: Path, host: str, ep: str) -> zenoh.Session:
    """A client session presenting ``host``'s certificate (of the fleet's CA) to ``ep``."""
    cfg = load_config(None, [f"transport.tls_root_ca={certs / 'ca.pem'}",
                             f"transport.tls_certificate={certs / host}.pem",
                             f"transport.tls_private_key={certs / host}.key"])  # fmt: skip
    return open_session(cfg.transport, mode="client", connect=[ep], listen=[], connect_timeout_s=5)


def _start(argv: list[str], said: str) -> subprocess.Popen:
    p = subprocess.Popen(argv, env={**os.environ}, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)  # fmt: skip
    line = p.stdout.readline()
    assert said in line, line + p.stdout.read()
    return p


def _drain(q: queue.Queue) -> list:
    out = []
    while not q.empty():
        out.append(q.get())
    return out


def _until_received(put, got: queue.Queue, want: bytes, what: str) -> None:
    """``put()`` until ``want`` arrives in ``got`` (a subscription takes a moment to spread)."""
    for _ in range(100):
        put()
        try:
            while got.get(timeout=0.1) != want:
                pass
            return
        except queue.Empty:
            continue
    raise AssertionError(f"{what}: nothing arrived")


def test_two_acl_routers_carry_the_fleet_and_drop_a_certified_stranger(certs):
    ep_a, ep_b = f"tls/localhost:{free_port()}", f"tls/localhost:{free_port()}"
    cert_a = {
        "root_ca_certificate": certs / "ca.pem",
        **{f"{s}_certificate": certs / "hosta.pem" for s in ("listen", "connect")},
        **{f"{s}_private_key": certs / "hosta.key" for s in ("listen", "connect")},
    }
    router_a = _start(
        [sys.executable, str(ZENOH_DIR / "zenoh_router.py"), str(ZENOH_DIR / "router_acl.json5"),
         "--cfg", f"listen/endpoints:{json.dumps([ep_a])}",
         *[x for k, v in cert_a.items() for x in ("--cfg", f"transport/link/tls/{k}:\"{v}\"")]],
        "access control on",
    )  # fmt: skip
    router_b = _start([sys.executable, "-c", ROUTER_B, str(certs), ep_b, ep_a], "listening")
    sessions: list[zenoh.Session] = []

    def client(host: str, ep: str) -> zenoh.Session:
        sessions.append(_client(certs, host, ep))
        return sessions[-1]

    try:
        a, b = client("hosta", ep_a), client("hostb", ep_b)  # the fleet, one on each host
        # the intruder's certificate is of the fleet's CA: mutual TLS admits it on both
        x_a, x_b, x_sub = (
            client("intruder", ep_a),
            client("intruder", ep_b),
            client("intruder", ep_b),
        )
        at_a, at_b, at_x = queue.Queue(), queue.Queue(), queue.Queue()
        a.declare_subscriber("navrl/results", lambda s: at_a.put(bytes(s.payload.to_bytes())))
        b.declare_subscriber("navrl/weights", lambda s: at_b.put(bytes(s.payload.to_bytes())))
        x_sub.declare_subscriber("navrl/**", lambda s: at_x.put(bytes(s.payload.to_bytes())))
        kept = [  # a token or queryable that is dropped is undeclared
            a.declare_queryable("navrl/infer/s0", lambda q: q.reply(q.key_expr, b"decision")),
            a.liveliness().declare_token("navrl/alive/infer_server/s0"),
        ]
        # the fleet across both routers: put, query and reply, liveliness
        _until_received(lambda: b.put("navrl/results", b"result"), at_a, b"result", "B to A")
        _until_received(lambda: a.put("navrl/weights", b"chunk"), at_b, b"chunk", "A to B")
        replies = [
            bytes(r.ok.payload.to_bytes()) for r in b.get("navrl/infer/s0", timeout=5) if r.ok
        ]
        assert replies == [b"decision"]
        alive = [
            str(r.ok.key_expr) for r in b.liveliness().get("navrl/alive/**", timeout=3) if r.ok
        ]
        assert alive == ["navrl/alive/infer_server/s0"]

        # the intruder, through either router: every kind of message, none arrives
        tried = 0
        kept.append(x_a.liveliness().declare_token("navrl/alive/sim_worker/fake-a"))
        kept.append(x_b.liveliness().declare_token("navrl/alive/infer_server/fake-b"))
        kept.append(x_a.declare_queryable("navrl/infer/fake", lambda q: q.reply(q.key_expr, b"x")))
        tried += 3
        own = {x_a: "navrl/alive/sim_worker/fake-a", x_b: "navrl/alive/infer_server/fake-b"}
        for x in (x_a, x_b):
            for i in range(20):
                x.put("navrl/results", b"forged result %d" % i)
                x.delete("navrl/results")
                tried += 2
            got = [r for r in x.get("navrl/infer/s0", timeout=1) if r.ok]
            assert got == [], "the intruder's query reached the fleet's queryable"
            seen = {
                str(r.ok.key_expr) for r in x.liveliness().get("navrl/alive/**", timeout=1) if r.ok
            }
            assert seen <= {own[x]}, f"the intruder saw others' liveliness tokens: {seen}"
            tried += 2
        # the fleet's own traffic keeps flowing, and still nothing of the intruder's
        _until_received(lambda: b.put("navrl/results", b"after"), at_a, b"after", "after")
        _until_received(lambda: a.put("navrl/weights", b"after"), at_b, b"after", "after")
        time.sleep(0.3)  # anything of the intruder's would be in at_a by now
        assert not any(m.startswith(b"forged") for m in _drain(at_a))
        answers = {
            bytes(r.ok.payload.to_bytes()) for r in b.get("navrl/infer/*", timeout=2) if r.ok
        }
        assert answers == {b"decision"}, answers  # not the intruder's queryable
        alive = {
            str(r.ok.key_expr) for r in a.liveliness().get("navrl/alive/**", timeout=2) if r.ok
        }
        assert alive == {"navrl/alive/infer_server/s0"}, alive
        assert _drain(at_x) == [], "the intruder's subscription got the fleet's messages"
        # keys outside the namespace are no one's, not even the fleet's
        outside: queue.Queue = queue.Queue()
        a.declare_subscriber("other/topic", lambda s: outside.put(1))
        for _ in range(10):
            b.put("other/topic", b"x")
        _until_received(lambda: b.put("navrl/results", b"flush"), at_a, b"flush", "flush")
        assert outside.empty(), "a key outside navrl/** crossed the routers"
        print(f"\nACL: {tried} intruder inputs tried, 0 arrived, {tried} refused by the routers")
        assert router_a.poll() is None and router_b.poll() is None
    finally:
        for s in sessions:
            s.close()
        for r in (router_a, router_b):
            r.send_signal(signal.SIGINT)
    assert router_a.wait(timeout=20) == 0 and router_b.wait(timeout=20) == 0


def test_the_deploy_acl_file_is_what_transport_builds_for_the_fleet_hosts():
    c = zenoh.Config.from_file(str(ZENOH_DIR / "router_acl.json5"))
    acl = json.loads(c.get_json("access_control"))
    for subject in acl["subjects"]:  # zenoh fills the properties the file leaves out
        for k in [k for k, v in subject.items() if v is None]:
            del subject[k]
    assert acl == access_control_settings("navrl", list(FLEET))
    assert acl["default_permission"] == "deny" and acl["rules"][0]["messages"] == list(ACL_MESSAGES)
    assert json.loads(c.get_json("transport/link/tls"))["enable_mtls"] is True
    assert json.loads(c.get_json("transport/link/protocols")) == ["tls"]


def test_access_control_settings_follow_the_namespace_and_refuse_no_names():
    t = load_config(None, ["transport.namespace=fleet/run7"]).transport
    c = zenoh_config(t, mode="router", listen=[], connect=[], acl_common_names=["h1"])
    acl = json.loads(c.get_json("access_control"))
    assert acl["enabled"] is True and acl["rules"][0]["key_exprs"] == ["fleet/run7/**"]
    assert acl["subjects"][0]["cert_common_names"] == ["h1"]
    assert json.loads(zenoh_config(t, mode="router").get_json("access_control"))["enabled"] is False
    with pytest.raises(ValueError, match="expected non-empty host CNs, got"):
        access_control_settings("navrl", [])
    with pytest.raises(ValueError, match=r"got \['h1', ''\]"):
        access_control_settings("navrl", ["h1", ""])
