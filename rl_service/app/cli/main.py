"""The ``navrl`` console script: parse, check, run one handler, and map errors to exit codes.

``rl_service.app.cli.main:main`` is the entry point (pyproject) and ``python -m
rl_service.app.cli`` runs it. The parser is :mod:`.parser`; what is checked before a command
starts (argument types, input files, the router) is :mod:`.checks`; the handlers are
:mod:`.offline`, :mod:`.fleet` and :mod:`.bench`.

Exit codes: 2 for a bad config, argument, input file or failed worker (``navrl: error:
...``), 1 for no router or a zenoh error, 130 on Ctrl-C.

Offers:
    main, build_parser (re-exported from :mod:`.parser` for the entry point's callers).
"""

from __future__ import annotations

import re
import sys

from rl_service.app.cli.checks import NEEDS_ROUTER, check_args, router_wait_s, wait_for_router
from rl_service.app.cli.parser import build_parser
from rl_service.config import ConfigError, load_config

__all__ = ["build_parser", "main"]


def main(argv: list[str] | None = None) -> int:
    """Run ``navrl``; returns the exit status (2 for a bad config or argument)."""
    from rl_service.app.fleet.supervisord import FleetError
    from rl_service.runtime.parallel import WorkerFailed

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
