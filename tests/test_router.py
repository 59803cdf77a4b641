"""The router process (rl_service.net.router): its start line, its endpoints, and routing.

``navrl router`` is a thin call into :func:`rl_service.net.router.main`; the CLI's own run of
it under supervisord is covered by tests/test_launch_roles.py.
"""

import os
import queue
import threading
import time

from rl_service.config import load_config
from rl_service.net.router import DEFAULT_LISTEN, RouterArgs, main, start_line
from rl_service.net.transport import free_port, open_session


def test_start_line_names_endpoints_routers_access_control_pid_and_namespace():
    cfg = load_config(None, ["transport.namespace=fleet"])
    line = start_line(cfg, ["tcp/127.0.0.1:1"], [], ())
    assert line == f"navrl router listening on tcp/127.0.0.1:1 (pid {os.getpid()}, namespace fleet)"
    line = start_line(cfg, ["tls/a:1", "tcp/b:2"], ["tls/c:3"], ("hosta", "hostb"))
    assert line.startswith(
        "navrl router listening on tls/a:1, tcp/b:2, connecting to tls/c:3, "
        "access control for hosta, hostb (pid "
    )


def test_router_args_default_to_nothing_and_the_listen_default_is_the_local_router():
    assert RouterArgs() == RouterArgs((), ())
    assert DEFAULT_LISTEN == ("tcp/127.0.0.1:7447",)  # fleet.router's and transport.connect's


def test_main_routes_between_two_clients_until_stopped(capsys):
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(None)
    stop = threading.Event()
    code: list[int] = []
    router = threading.Thread(target=lambda: code.append(main(cfg, RouterArgs((ep,)), stop)))
    router.start()
    try:
        got: queue.Queue = queue.Queue()
        with (
            open_session(cfg.transport, mode="client", connect=[ep], listen=[]) as a,
            open_session(cfg.transport, mode="client", connect=[ep], listen=[]) as b,
        ):
            a.declare_subscriber("navrl/test", lambda s: got.put(bytes(s.payload.to_bytes())))
            deadline = time.monotonic() + 30
            while True:  # until the subscription has reached the router: a put, then a wait
                b.put("navrl/test", b"via the router")
                try:
                    assert got.get(timeout=0.2) == b"via the router"
                    break
                except queue.Empty:
                    assert time.monotonic() < deadline, "nothing arrived through the router"
    finally:
        stop.set()
        router.join(timeout=30)
    assert not router.is_alive() and code == [0]
    assert f"navrl router listening on {ep} (pid {os.getpid()}, namespace navrl)" in (
        capsys.readouterr().err
    )
