"""The option groups several ``navrl`` subcommands share, and the int-list argument type.

``--config FILE`` with ``--set KEY=VALUE`` (every command that reads a config), a fleet
program's endpoints (``--connect``, a router's ``--listen``, a client's ``--router-wait``)
and the GRPO loop's ``--iterations``; :mod:`.parser` and :mod:`.bench_options` add them to
their subcommands.

Offers:
    add_config_args, add_set_arg, add_endpoint_args, add_iterations_arg, int_list.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rl_service.app.cli.checks import (
    ROUTER_WAIT_S,
    SUPERVISED_ROUTER_WAIT_S,
    endpoint_arg,
    non_negative,
)

__all__ = [
    "add_config_args",
    "add_endpoint_args",
    "add_iterations_arg",
    "add_set_arg",
    "int_list",
]


def int_list(text: str) -> tuple[int, ...]:
    """``0,1,2`` -> ``(0, 1, 2)``, each an int >= 0."""
    try:
        out = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints, got {text!r}") from None
    if not out or min(out) < 0:
        raise argparse.ArgumentTypeError(f"expected ints >= 0, got {text!r}")
    return out


def add_set_arg(p: argparse.ArgumentParser, example: str = "rvq.beam_width=32") -> None:
    """``--set KEY=VALUE`` (repeatable) into ``args.overrides``; ``example`` is its help's."""
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override one setting, e.g. --set {example} (repeatable)",
    )


def add_config_args(p: argparse.ArgumentParser) -> None:
    """``--config FILE`` and ``--set KEY=VALUE``: what every config-reading command takes."""
    p.add_argument("--config", type=Path, default=None, help="YAML config (default: built-in)")
    add_set_arg(p)


def add_endpoint_args(
    p: argparse.ArgumentParser, client: bool = True, listen: bool = False
) -> None:
    """A fleet program's endpoints, then ``--config`` and ``--set``.

    Args:
        p: The subcommand's parser.
        client: Also ``--router-wait`` (a client of a router waits for it; the router not).
        listen: Also ``--listen`` (the router's own endpoints).
    """
    if listen:
        p.add_argument(
            "--listen",
            action="append",
            default=[],
            type=endpoint_arg,
            metavar="ENDPOINT",
            help="endpoint to listen on (repeatable; default transport.listen, else "
            "tcp/127.0.0.1:7447)",
        )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        type=endpoint_arg,
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    if client:
        p.add_argument(
            "--router-wait",
            type=non_negative,
            default=None,
            metavar="S",
            help=f"seconds to wait for the router before giving up (default "
            f"{ROUTER_WAIT_S:g}; {SUPERVISED_ROUTER_WAIT_S:g} under supervisord)",
        )
    add_config_args(p)


def add_iterations_arg(p: argparse.ArgumentParser) -> None:
    """``--iterations N`` of the GRPO loop (``learner`` and ``up``)."""
    p.add_argument(
        "--iterations", type=int, default=None, help="GRPO iterations (default learner.iterations)"
    )
