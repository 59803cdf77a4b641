"""Zenoh's own transport security on loopback: a mutual-TLS-only router and its clients.

Certificates come from ``deploy/zenoh/make_certs.sh`` (the fleet's CA, one per host, and a
rogue CA's); the router is ``navrl router`` with the ``transport.tls_*`` keys, as in
``deploy/configs/two_host_a.yaml``. Skipped, saying why, without ``openssl`` or where this
zenoh build has no TLS links.
"""

import json
import os
import queue
import shutil
import signal
import subprocess
from pathlib import Path

import pytest
import zenoh

from rl_service.app.fleet.programs import router_argv
from rl_service.config import load_config
from rl_service.net.transport import free_port, open_session, tls_settings

MAKE_CERTS = Path(__file__).resolve().parent.parent / "deploy" / "zenoh" / "make_certs.sh"
ROUTER_JSON5 = MAKE_CERTS.parent / "router_tls.json5"


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make test certificates")
    d = tmp_path_factory.mktemp("certs")
    for out, host in ((d / "fleet", "hosta"), (d / "fleet", "hostb"), (d / "rogue", "hostx")):
        subprocess.run(["sh", str(MAKE_CERTS), str(out), host], check=True, capture_output=True)
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{free_port()}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5(
        "transport/link/tls",
        json.dumps(
            {
                "listen_certificate": str(d / "fleet" / "hosta.pem"),
                "listen_private_key": str(d / "fleet" / "hosta.key"),
            }
        ),
    )
    try:
        zenoh.open(c).close()
    except zenoh.ZError as exc:
        pytest.skip(f"this zenoh build cannot listen on tls/ endpoints: {exc}")
    return d


def _sets(ca: Path, cert: Path | None, key: Path | None, mutual=True) -> list[str]:
    out = [f"transport.tls_root_ca={ca}", f"transport.tls_mutual={str(mutual).lower()}"]
    if cert is not None:
        out += [f"transport.tls_certificate={cert}", f"transport.tls_private_key={key}"]
    return out


def _client(ep: str, sets: list[str]):
    cfg = load_config(None, sets)
    return open_session(cfg.transport, mode="client", connect=[ep], listen=[], connect_timeout_s=3)


def test_a_tls_only_router_takes_a_fleet_certificate_and_refuses_the_others(certs):
    fleet, rogue = certs / "fleet", certs / "rogue"
    ep = f"tls/localhost:{free_port()}"
    router_sets = _sets(fleet / "ca.pem", fleet / "hosta.pem", fleet / "hosta.key")
    router = subprocess.Popen(
        router_argv(ep, sets=router_sets),
        env={**os.environ}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        assert "listening" in router.stdout.readline()
        good = _sets(fleet / "ca.pem", fleet / "hostb.pem", fleet / "hostb.key")
        got: queue.Queue = queue.Queue()
        with _client(ep, good) as a, _client(ep, good) as b:  # both hosts' certificates
            a.declare_subscriber("tls/test", lambda s: got.put(bytes(s.payload.to_bytes())))
            pub = b.declare_publisher("tls/test")
            for _ in range(100):  # until the subscription has reached the router
                pub.put(b"over mutual TLS")
                try:
                    assert got.get(timeout=0.1) == b"over mutual TLS"
                    break
                except queue.Empty:
                    continue
            else:
                raise AssertionError("no message over the TLS router")
        refused = {
            "no client certificate": _sets(fleet / "ca.pem", None, None, mutual=False),
            "a certificate of another CA": _sets(
                rogue / "ca.pem", rogue / "hostx.pem", rogue / "hostx.key"
            ),  # fmt: skip
            "our CA, another CA's certificate": _sets(
                fleet / "ca.pem", rogue / "hostx.pem", rogue / "hostx.key"
            ),  # fmt: skip
        }
        for what, sets in refused.items():
            with pytest.raises(zenoh.ZError):
                _client(ep, sets).close()
                pytest.fail(f"the TLS router accepted a client with {what}")
        with pytest.raises(zenoh.ZError):  # and no plain tcp on its port
            _client(ep.replace("tls/localhost", "tcp/127.0.0.1"), []).close()
        assert router.poll() is None
    finally:
        router.send_signal(signal.SIGINT)
        assert router.wait(timeout=20) == 0


def test_the_zenohd_router_config_is_tls_only_with_mutual_authentication():
    c = zenoh.Config.from_file(str(ROUTER_JSON5))
    assert json.loads(c.get_json("transport/link/protocols")) == ["tls"]
    tls = json.loads(c.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"].endswith("ca.pem")
    assert json.loads(c.get_json("listen/endpoints"))[0].startswith("tls/")


def test_tls_settings_of_the_transport_config():
    cfg = load_config(None, ["transport.tls_root_ca=ca.pem", "transport.tls_certificate=h.pem",
                             "transport.tls_private_key=h.key"])  # fmt: skip
    assert tls_settings(cfg.transport) == {
        "root_ca_certificate": "ca.pem",
        "listen_certificate": "h.pem",
        "listen_private_key": "h.key",
        "connect_certificate": "h.pem",
        "connect_private_key": "h.key",
        "enable_mtls": True,
    }
    assert tls_settings(load_config().transport) == {}
    with pytest.raises(ValueError, match="tls_certificate and tls_private_key both"):
        load_config(None, ["transport.tls_certificate=h.pem"])
