"""Zenoh's access control on loopback: two routers of a two-host fleet, mutual TLS and ACL.

Router A runs ``deploy/zenoh/router_acl.json5`` (through ``deploy/zenoh/zenoh_router.py``,
as a site without ``zenohd`` would); router B, joined to A, is built by
:func:`rl_service.net.transport.zenoh_config` with ``acl_common_names``. Certificates come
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

from rl_service.app.fleet.programs import infer_server_argv, learner_argv, sim_worker_argv
from rl_service.config import load_config
from rl_service.net.transport import (
    ACL_MESSAGES,
    access_control_settings,
    free_port,
    open_session,
    zenoh_config,
)

ZENOH_DIR = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"
FLEET = ("hosta", "hostb")

# Router B: `navrl router` settings plus the ACL, as rl_service.net.transport builds them.
ROUTER_B = """
import signal, sys, threading
from rl_service.config import load_config
from rl_service.net.transport import open_session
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
    """A router process, once its first line says ``said`` (killed if it says otherwise)."""
    p = subprocess.Popen(argv, env={**os.environ}, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)  # fmt: skip
    line = p.stdout.readline()
    if said not in line:
        p.kill()
        raise AssertionError(f"expected {said!r} from {argv[:3]}, got: {line}{p.stdout.read()}")
    return p


def _stop(procs: dict[str, subprocess.Popen]) -> dict[str, int | str]:
    """SIGINT to every process still running; their exit codes ("killed" after 20 s)."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    codes: dict[str, int | str] = {}
    for name, p in procs.items():
        try:
            codes[name] = p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            codes[name] = "killed"
    return codes


def _drain(q: queue.Queue) -> list:
    out = []
    while not q.empty():
        out.append(q.get())
    return out


def _until_received(put, got: queue.Queue, want: bytes, what: str) -> list:
    """``put()`` until ``want`` arrives in ``got`` (a subscription takes a moment to spread);
    returns what arrived before it (a negative check asserts on those: they are taken off
    ``got``)."""
    before = []
    for _ in range(100):
        put()
        try:
            while (m := got.get(timeout=0.1)) != want:
                before.append(m)
            return before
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
    routers: dict[str, subprocess.Popen] = {}
    sessions: list[zenoh.Session] = []

    def client(host: str, ep: str) -> zenoh.Session:
        sessions.append(_client(certs, host, ep))
        return sessions[-1]

    try:
        routers["a"] = _start(
            [sys.executable, str(ZENOH_DIR / "zenoh_router.py"),
             str(ZENOH_DIR / "router_acl.json5"), "--cfg", f"listen/endpoints:{json.dumps([ep_a])}",
             *[x for k, v in cert_a.items() for x in ("--cfg", f"transport/link/tls/{k}:\"{v}\"")]],
            "access control on",
        )  # fmt: skip
        routers["b"] = _start([sys.executable, "-c", ROUTER_B, str(certs), ep_b, ep_a], "listening")
        a, b = client("hosta", ep_a), client("hostb", ep_b)  # the fleet, one on each host
        a2 = client("hosta", ep_a)  # another of host A's: its puts to `a` cross router A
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
        outside: queue.Queue = queue.Queue()  # declared now: it has spread by its test below
        a.declare_subscriber("other/topic", lambda s: outside.put(1))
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
        # the fleet's own traffic keeps flowing, and still nothing of the intruder's. No
        # fixed wait: a fleet message sent after the forgeries on each path they took to
        # `a` (x_b's: router B, the B-A link, router A; x_a's: router A), waited for. The
        # forgeries preceded, on their own links, the intruder's queries that the routers
        # handled above, and every link forwards in order, so a forgery a router had let
        # through would be ahead of the sentinel on the link to `a`: in what came before.
        came = _until_received(lambda: b.put("navrl/results", b"after"), at_a, b"after", "B")
        came += _until_received(lambda: a2.put("navrl/results", b"after A"), at_a, b"after A", "A")
        came += _drain(at_a)
        assert not any(m.startswith(b"forged") for m in came), came
        _until_received(lambda: a.put("navrl/weights", b"after"), at_b, b"after", "after")
        answers = {
            bytes(r.ok.payload.to_bytes()) for r in b.get("navrl/infer/*", timeout=2) if r.ok
        }
        assert answers == {b"decision"}, answers  # not the intruder's queryable
        alive = {
            str(r.ok.key_expr) for r in a.liveliness().get("navrl/alive/**", timeout=2) if r.ok
        }
        assert alive == {"navrl/alive/infer_server/s0"}, alive
        # x_sub is router B's client as b is: router B would have handed it the fleet's
        # messages b got (all of them before b's "after", which b has), and the A-side ones
        # that crossed to B before it
        assert _drain(at_x) == [], "the intruder's subscription got the fleet's messages"
        # keys outside the namespace are no one's, not even the fleet's
        for _ in range(10):
            b.put("other/topic", b"x")
        _until_received(lambda: b.put("navrl/results", b"flush"), at_a, b"flush", "flush")
        assert outside.empty(), "a key outside navrl/** crossed the routers"
        print(f"\nACL: {tried} intruder inputs tried, 0 arrived, {tried} refused by the routers")
        assert [r.poll() for r in routers.values()] == [None, None]
    finally:
        for s in sessions:
            s.close()
        codes = _stop(routers)
    assert codes == {"a": 0, "b": 0}, codes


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


def test_a_two_host_fleet_runs_through_acl_routers_and_an_intruder_reaches_none_of_it(
    certs, assets, tmp_path
):
    """The real fleet over two ACL routers: host A (router_acl.json5) has the learner and the
    inference server, host B (transport's ACL) the two workers, every process presenting its
    host's certificate. One iteration completes. The attacker of the fault suite, with a
    certificate of the fleet's CA under another CN, connects to B the whole time: it captures
    nothing, no query of the fleet's reaches its impostor, and none of its forgeries or fake
    tokens reaches a process (no envelope refused anywhere: they never arrive)."""
    from rl_service.net.envelope import FleetAuth
    from rl_service.net.messages import StatusRecord, decode
    from rl_service.net.transport import subscribe
    from tests.attacker import Attacker
    from tests.fleet import FAULT_SETS as SETS
    from tests.fleet import KEY

    ep_a, ep_b = f"tls/localhost:{free_port()}", f"tls/localhost:{free_port()}"
    files = {h: {"root_ca_certificate": str(certs / "ca.pem"),
                 **{f"{s}_certificate": str(certs / f"{h}.pem") for s in ("listen", "connect")},
                 **{f"{s}_private_key": str(certs / f"{h}.key") for s in ("listen", "connect")}}
             for h in (*FLEET, "intruder")}  # fmt: skip
    procs: dict[str, subprocess.Popen] = {}
    env = {**os.environ, "NAVRL_FLEET_KEY": KEY, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}

    def sets(host: str) -> list[str]:  # the fleet's settings and the host's certificate
        return [*SETS, f"transport.tls_root_ca={certs / 'ca.pem'}",
                f"transport.tls_certificate={certs / host}.pem",
                f"transport.tls_private_key={certs / host}.key"]  # fmt: skip

    def spawn(name: str, argv: list[str]) -> subprocess.Popen:
        log = open(tmp_path / f"{name}.log", "w")  # noqa: SIM115 - closed with the process
        procs[name] = subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT)
        return procs[name]

    status: queue.Queue = queue.Queue()
    run = tmp_path / "run"
    attacker = watch = fleet_b = None
    try:
        procs["router_a"] = _start(
            [sys.executable, str(ZENOH_DIR / "zenoh_router.py"),
             str(ZENOH_DIR / "router_acl.json5"), "--cfg", f"listen/endpoints:{json.dumps([ep_a])}",
             "--cfg", f"transport/link/tls:{json.dumps({**files['hosta'], 'enable_mtls': True})}"],
            "access control on",
        )  # fmt: skip
        procs["router_b"] = _start(
            [sys.executable, "-c", ROUTER_B, str(certs), ep_b, ep_a], "listening"
        )
        # the intruder: there before anyone, and throughout
        attacker = Attacker(ep_b, tls={**files["intruder"], "enable_mtls": True})
        watch = _client(certs, "hosta", ep_a)
        auth = FleetAuth(KEY.encode(), "navrl", "status/acl")
        subscribe(watch, "navrl/status/**", auth, status.put)
        ckpt = assets / "sft.safetensors"
        spawn("s0", infer_server_argv("s0", ckpt, ep_a, sets=sets("hosta")))
        for w in ("w0", "w1"):
            spawn(w, sim_worker_argv(w, assets / "rvq.safetensors", ep_b, sets=sets("hostb")))
        learner = spawn("learner", learner_argv(
            run, ckpt, assets / "pool.json", ep_a, sets=sets("hosta"), iterations=1
        ))  # fmt: skip
        while learner.poll() is None:  # forgeries of every kind while the rollouts run
            attacker.forge_everything()
            attacker.replay_everything()
            time.sleep(1.0)
        assert learner.returncode == 0, (tmp_path / "learner.log").read_text()[-3000:]
        attacker.forge_everything()
        rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        assert [(r["iteration"], r["episodes"]) for r in rows] == [(1, 4)], rows
        # No fixed wait for the forgeries to have arrived: a sentinel after them on their
        # path, from a client of router B (as the attacker is) with host B's certificate,
        # which the routers carry: an unsigned payload to each process (router B -> w0, w1;
        # router B -> router A -> s0's weights), which it refuses and counts. A process's
        # status record that names the sentinel as its last refusal was published after it
        # arrived, so after any forgery that went the same links before it (each forwards
        # in order): the sentinel must be its only refusal.
        sentinel = b"SENTINEL, after the forgeries"
        to = {"w0": "navrl/jobs/w0", "w1": "navrl/jobs/w1", "s0": "navrl/weights"}
        fleet_b = _client(certs, "hostb", ep_b)
        for key in to.values():
            fleet_b.put(key, sentinel)
        latest: dict[str, dict] = {}
        deadline = time.monotonic() + 30
        while set(latest) < set(to) and time.monotonic() < deadline:
            try:
                opened = status.get(timeout=0.5)
            except queue.Empty:
                continue
            rec = decode(opened.body, StatusRecord)
            last = str(rec.metrics.get("auth_last_refusal", ""))
            if rec.process_id in to and last.startswith(to[rec.process_id]) and "SENT" in last:
                latest[rec.process_id] = rec.metrics
        assert set(latest) == set(to), latest
        for pid in to:  # the sentinel alone: none of the intruder's inputs arrived
            assert latest[pid]["auth_refused"] == 1, (pid, latest[pid])
            assert latest[pid]["auth_refused_unsigned"] == 1, (pid, latest[pid])
        assert latest["w0"]["unannounced_servers"] == 0  # the fake token never reached B's
        assert dict(attacker.captured) == {} and attacker.queries == [], "the intruder saw traffic"
        tried = attacker.total()
        print(f"\nACL fleet: {tried} intruder inputs tried ({len(attacker.sent)} kinds), 0 arrived")
        assert tried > 0
        assert {n: p.poll() for n, p in procs.items() if n != "learner"} == dict.fromkeys(
            [n for n in procs if n != "learner"]
        )
    finally:
        for closeable in (attacker, watch, fleet_b):
            if closeable is not None:
                closeable.close()
        codes = _stop(procs)
    assert set(codes.values()) == {0}, codes
