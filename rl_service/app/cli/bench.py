"""``navrl bench ...``: the handler that runs one benchmark and writes its JSON report.

Offers:
    _cmd_bench (the handler of ``navrl bench``), emit (a report to stdout and/or ``--out``).
"""

from __future__ import annotations

import argparse
import json

from rl_service.config import load_config


def emit(report: dict, args: argparse.Namespace) -> None:
    """Print ``report`` as JSON (with ``--json`` or without ``--out``) and write it to ``--out``."""
    text = json.dumps(report, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    if args.json or not args.out:
        print(text)


def _cmd_bench(args: argparse.Namespace) -> int:
    """``navrl bench {rvq,infer,e2e,sim,learn,loop,load,soak,chaos}``."""
    cfg = load_config(args.config, args.overrides)
    if args.which == "rvq":
        from rl_service.app.bench import rvq

        emit(rvq.run(cfg, train=args.train, test=args.test, seed=args.seed), args)
    elif args.which == "infer":
        from rl_service.app.bench import infer

        hf = tuple(args.hf) or (("config",) if cfg.policy.backend == "hf" else ())
        report = infer.run(
            cfg, dtype=args.dtype, hf_models=hf, max_row_s=args.max_row_s, server=args.server_path
        )
        emit(report, args)
    elif args.which == "e2e":
        from rl_service.app.bench import e2e

        emit(e2e.run(cfg, list(args.overrides)), args)
    elif args.which == "sim":
        from rl_service.app.bench import sim

        emit(sim.run(episodes_per_scene=args.episodes), args)
    elif args.which == "loop":
        from rl_service.app.bench import loop

        etas = args.max_staleness or (0, 1)
        emit(loop.run(args.config, args.overrides, etas, args.budget_s, args.root, args.seed), args)
    elif args.which == "load":
        from rl_service.app.bench import load

        workers = tuple(args.workers or (64, 256))
        emit(
            load.run(workers, args.duration, args.think_ms, args.root, True, args.overrides),
            args,
        )
    elif args.which == "soak":
        from rl_service.app.bench import soak

        minutes = 60.0 if args.minutes is None else args.minutes
        emit(soak.run(minutes * 60.0, args.root, tuple(args.overrides)), args)
    elif args.which == "chaos":
        from rl_service.app.bench import chaos

        minutes = 20.0 if args.minutes is None else args.minutes
        emit(chaos.run(minutes * 60.0, args.seed, args.root, tuple(args.overrides)), args)
    elif args.which == "learn":
        from rl_service.app.bench import learn

        emit(
            learn.run(
                args.config,
                args.overrides,
                args.placebo,
                args.budget_s,
                args.root,
                args.seed,
                max_staleness=args.max_staleness,
                seeds=args.seeds,
                placebo_seeds=args.placebo_seeds,
            ),
            args,
        )
    return 0
