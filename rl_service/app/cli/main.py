"""The ``navrl`` console script: parse, check, run one handler, and map errors to exit codes.

``rl_service.app.cli.main:main`` is the entry point (pyproject) and ``python -m
rl_service.app.cli`` runs it. The parser is :mod:`.parser`; what is checked before a command
starts (argument types, input files, the router) is :mod:`.checks`; the handlers are
:mod:`.offline`, :mod:`.fleet` and :mod:`.bench`.

Exit codes: 2 for a bad config, argument, input file or failed worker (``navrl: error:
...``), 1 for no router or a zenoh error, 130 on Ctrl-C (SIGINT), also when the command was
started with SIGINT ignored (see :func:`hear_ctrl_c`).

Offers:
    main, hear_ctrl_c, build_parser (re-exported from :mod:`.parser` for the entry point's callers).
"""

from __future__ import annotations

import re
import signal
import sys
import threading

from rl_service.app.cli.checks import NEEDS_ROUTER, check_args, router_wait_s, wait_for_router
from rl_service.app.cli.parser import build_parser
from rl_service.config import ConfigError, load_config

__all__ = ["build_parser", "hear_ctrl_c", "main"]


def hear_ctrl_c() -> None:
    """Make SIGINT raise KeyboardInterrupt again where it arrived ignored.

    A program started in the background of a non-interactive shell (``cmd &`` in a script or
    a CI job) inherits SIGINT ignored, across exec, and CPython then installs no
    KeyboardInterrupt handler: ``navrl status`` would sit out its router wait and a fleet's
    ``navrl bench learn`` could not stop its children with SIGINT. Every navrl command stops
    on SIGINT whoever started it (the role processes install their own handlers the same
    way). A handler someone else installed (a caller of :func:`main` in-process) is kept.
    """
    if threading.current_thread() is threading.main_thread():
        if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
            signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: list[str] | None = None) -> int:
    """Run ``navrl``; returns the exit status (2 for a bad config or argument)."""
    from rl_service.app.fleet.supervisord import FleetError
    from rl_service.runtime.parallel import WorkerFailed

    hear_ctrl_c()
    args = build_parser().parse_args(argv)
    try:
        check_args(args)
        if args.command in NEEDS_ROUTER:
            cfg = load_config(args.config, args.overrides)
            wait_for_router(args.connect or cfg.transport.connect, router_wait_s(args))
        return args.func(args)
    except (ConfigError, FileNotFoundError, ValueError, WorkerFailed, FleetError) as exc:
        print(f"navrl: error: {exc}", file=sys.stderr)
        return 2
    except ConnectionError as exc:  # no router (before or while opening a session)
        print(f"navrl {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"navrl {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        zenoh = sys.modules.get("zenoh")
        if zenoh is None or not isinstance(exc, zenoh.ZError):
            raise
        # zenoh's message ends with the Rust source location: keep what it says, not where
        text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc))
        print(f"navrl {args.command}: error: zenoh: {text}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
