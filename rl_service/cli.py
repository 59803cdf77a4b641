"""The ``navrl`` command line: argument parsing only; each subcommand calls a typed entry point.

Subcommands so far:
    navrl config show [FILE] [--set k=v ...]   every setting with its unit and doc
    navrl config check FILE                    validate a config file
    navrl bench rvq [--json] [--out F]         RVQ tokenizer precision and speed
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rl_service.config import ConfigError, describe_config, load_config


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None, help="YAML config (default: built-in)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one setting, e.g. --set rvq.beam_width=32 (repeatable)",
    )


def _cmd_config(args: argparse.Namespace) -> int:
    cfg = load_config(args.file, args.overrides)
    if args.action == "check":
        print(f"{args.file or '<defaults>'}: ok")
        return 0
    width = max(len(k) for k, *_ in describe_config(cfg))
    for key, value, unit, doc in describe_config(cfg):
        print(f"{key:<{width}}  {value!r:<22} {unit:<16} {doc}")
    return 0


def _emit(report: dict, args: argparse.Namespace) -> None:
    text = json.dumps(report, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    if args.json or not args.out:
        print(text)


def _cmd_bench(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, args.overrides)
    if args.which == "rvq":
        from rl_service.bench import rvq

        _emit(rvq.run(cfg, train=args.train, test=args.test, seed=args.seed), args)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``navrl`` argument parser (exposed for tests and docs)."""
    parser = argparse.ArgumentParser(prog="navrl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("config", help="show or check a config")
    p.add_argument("action", choices=["show", "check"])
    p.add_argument("file", nargs="?", type=Path, default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=_cmd_config)

    p = sub.add_parser("bench", help="performance benchmarks (JSON out)")
    p.add_argument("which", choices=["rvq"])
    p.add_argument("--json", action="store_true", help="print the JSON report to stdout")
    p.add_argument("--out", type=Path, default=None, help="also write the report here")
    p.add_argument("--train", type=int, default=100_000, help="training chunks (rvq)")
    p.add_argument("--test", type=int, default=10_000, help="held-out chunks (rvq)")
    p.add_argument("--seed", type=int, default=0)
    _add_config_args(p)
    p.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``navrl``; returns the exit status (2 for a bad config or argument)."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"navrl: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
