"""Handlers of the fleet commands of ``navrl``: the role processes and fleets of them.

``router``, ``sim-worker``, ``infer-server`` and ``learner`` run one process of a fleet
each (their command lines: :mod:`rl_service.app.fleet.programs`); ``up``, ``down`` and
``status`` start, stop and watch a fleet under supervisord (:mod:`rl_service.app.fleet`).

Offers:
    the ``_cmd_*`` handler of each command above.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rl_service.app.cli.checks import router_wait_s, wait_for_router
from rl_service.app.cli.offline import nproc, path_or_none
from rl_service.config import load_config


def _cmd_router(args: argparse.Namespace) -> int:
    from rl_service.net.router import RouterArgs
    from rl_service.net.router import main as router_main

    cfg = load_config(args.config, args.overrides)
    return router_main(cfg, RouterArgs(tuple(args.listen), tuple(args.connect)))


def _cmd_sim_worker(args: argparse.Namespace) -> int:
    from sim_worker.worker import WorkerArgs
    from sim_worker.worker import main as worker_main

    cfg = load_config(args.config, args.overrides)
    return worker_main(cfg, WorkerArgs(args.id, str(args.tokenizer), tuple(args.connect)))


def _cmd_infer_server(args: argparse.Namespace) -> int:
    from inference_server.server import ServerArgs
    from inference_server.server import main as server_main

    cfg = load_config(args.config, args.overrides)
    floor = str(args.floor_file) if args.floor_file else ""
    return server_main(
        cfg,
        ServerArgs(args.id, str(args.checkpoint), tuple(args.connect), floor_file=floor),
    )


def _cmd_learner(args: argparse.Namespace) -> int:
    from learner.entrypoints import learner_ranks

    cfg = load_config(args.config, args.overrides)
    return learner_ranks(
        path_or_none(args.config), list(args.overrides), args.id, str(args.run_dir),
        str(args.checkpoint), str(args.pool), list(args.connect), args.iterations,
        nproc(args, cfg),
    )  # fmt: skip


def _cmd_up(args: argparse.Namespace) -> int:
    from rl_service.app.fleet.keys import RUN_ID_FILE, log_dir
    from rl_service.app.fleet.launch import RESOLVED
    from rl_service.app.fleet.launchers import up

    launcher = [f"fleet.launcher={args.launcher}"] if args.launcher else []
    cfg = load_config(args.config_file, [*args.overrides, *launcher])
    path = up(cfg, args.config_file, args.iterations)
    run = path.parent
    run_id = (run / RUN_ID_FILE).read_text().strip()
    print(
        f"fleet started: {', '.join(cfg.fleet.roles)} running (run {run_id}; logs in "
        f"{log_dir(run, run_id)}; status: navrl status --config {run / RESOLVED}; stop: "
        f"navrl down {cfg.fleet.run_dir})"
    )
    return 0


def _cmd_down(args: argparse.Namespace) -> int:
    from rl_service.app.fleet.launchers import down

    run = args.run
    if run.is_file():  # the config given to up: its fleet.run_dir
        run = Path(load_config(run).fleet.run_dir)
    down(run)
    print(f"fleet of {run} stopped")
    return 0


def _cmd_status(args: argparse.Namespace) -> int:
    from rl_service.app.fleet.keys import fleet_transport
    from rl_service.app.fleet.launchers import fleet_report
    from rl_service.app.status import follow

    cfg = load_config(args.config, args.overrides)
    report = fleet_report(cfg.fleet.run_dir)  # the supervised programs, before any router wait
    if report:
        print(report + "\n", flush=True)
    cfg = fleet_transport(cfg)  # the run id (and key) of the fleet navrl up started there
    connect = args.connect or cfg.transport.connect
    wait_for_router(connect, router_wait_s(args))
    return follow(cfg, tuple(connect), args.follow, args.seconds)
