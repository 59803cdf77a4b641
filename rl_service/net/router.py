"""The router process: what ``navrl router`` runs.

PyPI's zenoh has no ``zenohd`` binary, but a Python session opened in router mode routes, so
the router is that session: it listens on its endpoints, connects to other hosts' routers,
applies the zenoh access control of ``transport.acl_common_names`` (default deny, the fleet's
keys only over TLS links of the named hosts), writes its start line to stderr and routes
until SIGINT or SIGTERM. It opens no fleet key and sends no message; a site that runs
``zenohd`` uses the same endpoints instead.

Offers:
    RouterArgs: the process arguments (endpoints to listen on and to connect to).
    DEFAULT_LISTEN: where a router listens when neither the arguments nor the config say.
    start_line: the line the router writes once its session is open.
    main: run the router until a signal (or ``stop``); the CLI's ``navrl router`` calls it.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass

from rl_service.config import NavrlConfig
from rl_service.net.transport import open_session

__all__ = ["DEFAULT_LISTEN", "RouterArgs", "main", "start_line"]

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)


@dataclass(frozen=True)
class RouterArgs:
    """Process arguments.

    Attributes:
        listen: Endpoints to listen on; () takes ``transport.listen``, else DEFAULT_LISTEN.
        connect: Endpoints of other routers to connect to.
    """

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()


def start_line(
    cfg: NavrlConfig, listen: Sequence[str], connect: Sequence[str], acl: Sequence[str]
) -> str:
    """The router's start line: where it listens, what it joins, its access control, pid.

    ``navrl up`` waits for its ``navrl router listening on`` prefix
    (:mod:`rl_service.app.fleet.launch`).
    """
    joined = f", connecting to {', '.join(connect)}" if connect else ""
    acl_on = f", access control for {', '.join(acl)}" if acl else ""
    return (
        f"navrl router listening on {', '.join(listen)}{joined}{acl_on} (pid {os.getpid()}, "
        f"namespace {cfg.transport.namespace})"
    )


def main(cfg: NavrlConfig, args: RouterArgs, stop: threading.Event | None = None) -> int:
    """Route until SIGINT / SIGTERM (or ``stop``, when given); returns the exit status 0.

    Args:
        cfg: The config; its ``transport`` section opens the session (TLS, access control).
        args: Where to listen and what to connect to.
        stop: Set to end the router; signal handlers are installed only when this runs on
            the main thread.

    Returns:
        0 once stopped.
    """
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    listen = list(args.listen or cfg.transport.listen or DEFAULT_LISTEN)
    connect = list(args.connect)
    acl = cfg.transport.acl_common_names
    with open_session(
        cfg.transport, mode="router", listen=listen, connect=connect, acl_common_names=acl
    ):
        print(start_line(cfg, listen, connect, acl), file=sys.stderr, flush=True)
        stop.wait()
    return 0
