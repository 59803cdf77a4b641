"""The one writer of role command lines: the argv of each ``navrl`` role program.

A fleet is four kinds of process, each a ``navrl`` subcommand: the zenoh router, simulator
workers, inference servers and the learner. Everything that starts one (``navrl up``'s
supervisord programs, ``navrl bench e2e`` and ``bench learn``, the tests) takes its command
line from here, so a renamed flag is one edit.

Every function returns a whole argv, starting with the interpreter
(``python -m rl_service.app.cli``, i.e. ``navrl`` in this environment). The common tail is
the same for every role: ``--connect`` once per endpoint, ``--router-wait`` (clients only,
when given), ``--config`` (when given) and one ``--set`` per override.

The programs of a fleet (:func:`fleet_programs`, what ``navrl up`` hands to supervisord) are
these command lines with a name, a start priority and supervisord's restart policy.

Offers:
    NAVRL, navrl_argv, router_argv, infer_server_argv, sim_worker_argv, learner_argv;
    Program, fleet_programs, router_wait_s, LEARNER_STARTSECS.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

from rl_service.config import NavrlConfig

__all__ = [
    "LEARNER_STARTSECS",
    "NAVRL",
    "Program",
    "fleet_programs",
    "router_wait_s",
    "infer_server_argv",
    "learner_argv",
    "navrl_argv",
    "router_argv",
    "sim_worker_argv",
]

NAVRL = (sys.executable, "-m", "rl_service.app.cli")  # the navrl CLI of this interpreter

Endpoints = str | Sequence[str]
PathLike = str | Path


def navrl_argv(*args: object) -> list[str]:
    """``navrl ARGS...`` as an argv (each argument as ``str``)."""
    return [*NAVRL, *(str(a) for a in args)]


def _endpoints(endpoints: Endpoints) -> list[str]:
    return [endpoints] if isinstance(endpoints, str) else list(endpoints)


def _tail(
    connect: Endpoints,
    config: PathLike | None,
    sets: Sequence[str],
    router_wait: float | None = None,
) -> list[str]:
    """``--connect EP ... [--router-wait S] [--config F] [--set K=V ...]``."""
    out = [x for ep in _endpoints(connect) for x in ("--connect", ep)]
    if router_wait is not None:
        out += ["--router-wait", f"{router_wait:g}"]
    if config is not None:
        out += ["--config", str(config)]
    return out + [x for s in sets for x in ("--set", s)]


def router_argv(
    listen: Endpoints,
    connect: Endpoints = (),
    config: PathLike | None = None,
    sets: Sequence[str] = (),
) -> list[str]:
    """``navrl router``: listens on each of ``listen``, connects to each of ``connect``.

    Args:
        listen: Endpoint(s) to listen on, e.g. ``tcp/127.0.0.1:7447``.
        connect: Other routers to connect to (other hosts').
        config: The config file every program of the fleet loads.
        sets: ``KEY=VALUE`` overrides (``--set``).
    """
    argv = navrl_argv("router")
    argv += [x for ep in _endpoints(listen) for x in ("--listen", ep)]
    return argv + _tail(connect, config, sets)


def infer_server_argv(
    id: str,
    checkpoint: PathLike,
    connect: Endpoints,
    config: PathLike | None = None,
    sets: Sequence[str] = (),
    router_wait: float | None = None,
    floor_file: PathLike | None = None,
) -> list[str]:
    """``navrl infer-server``: serves ``checkpoint`` until the learner publishes.

    Args:
        id: Server id, unique in the fleet.
        checkpoint: The policy it serves first.
        connect: Router endpoint(s).
        config: The config file.
        sets: ``KEY=VALUE`` overrides.
        router_wait: Seconds to wait for the router (None: the CLI's default).
        floor_file: Where the server keeps its version floor across restarts (None: none).
    """
    argv = navrl_argv("infer-server", "--id", id, "--checkpoint", checkpoint)
    if floor_file is not None:
        argv += ["--floor-file", str(floor_file)]
    return argv + _tail(connect, config, sets, router_wait)


def sim_worker_argv(
    id: str,
    tokenizer: PathLike,
    connect: Endpoints,
    config: PathLike | None = None,
    sets: Sequence[str] = (),
    router_wait: float | None = None,
) -> list[str]:
    """``navrl sim-worker``: a simulator worker decoding chunks with ``tokenizer``.

    Args:
        id: Worker id, unique in the fleet.
        tokenizer: The RVQ tokenizer of the served policy.
        connect: Router endpoint(s).
        config: The config file.
        sets: ``KEY=VALUE`` overrides.
        router_wait: Seconds to wait for the router (None: the CLI's default).
    """
    argv = navrl_argv("sim-worker", "--id", id, "--tokenizer", tokenizer)
    return argv + _tail(connect, config, sets, router_wait)


def learner_argv(
    run_dir: PathLike,
    checkpoint: PathLike,
    pool: PathLike,
    connect: Endpoints,
    config: PathLike | None = None,
    sets: Sequence[str] = (),
    router_wait: float | None = None,
    id: str | None = None,
    iterations: int | None = None,
    nproc: int | None = None,
) -> list[str]:
    """``navrl learner``: the GRPO learner of ``run_dir`` (a rerun resumes it).

    Args:
        run_dir: The run folder (metrics, checkpoints, state).
        checkpoint: The SFT checkpoint (the reference policy).
        pool: The episode pool (``navrl pool``).
        connect: Router endpoint(s).
        config: The config file.
        sets: ``KEY=VALUE`` overrides.
        router_wait: Seconds to wait for the router (None: the CLI's default).
        id: Learner id (None: the CLI's default, ``learner0``).
        iterations: GRPO iterations (None: ``learner.iterations``).
        nproc: Data-parallel ranks (None: ``learner.distributed.nproc``).
    """
    argv = navrl_argv("learner")
    if id is not None:
        argv += ["--id", id]
    argv += ["--run-dir", str(run_dir), "--checkpoint", str(checkpoint), "--pool", str(pool)]
    argv += _tail(connect, config, sets, router_wait)
    if iterations is not None:
        argv += ["--iterations", str(iterations)]
    if nproc is not None:
        argv += ["--nproc", str(nproc)]
    return argv


class Program(NamedTuple):
    """One supervised program: its name, argv, start priority, autorestart value and role."""

    name: str
    argv: list[str]
    priority: int
    autorestart: str  # supervisord's: true, false or unexpected
    role: str = ""  # of fleet.roles ("" for a program not of a fleet)
    startsecs: int | None = None  # s: its own supervisord startsecs (None: the fleet's)


# s: the learner's own startsecs. Its start-up is judged by its start line and its crashes
# before it (wait_running) instead: a short run may finish within fleet.startsecs, and an
# exit within startsecs, even 0, is a failed start to supervisord (restarted, then FATAL).
LEARNER_STARTSECS = 1


def router_wait_s(startsecs: int) -> float:
    """How long a supervised client waits for the router: half of ``startsecs``.

    So a client that finds no router exits within ``startsecs``: a failed start, which
    supervisord retries ``startretries`` times and then marks FATAL (a later exit would
    count as a crash of a running program and be restarted for ever).
    """
    return startsecs / 2


def fleet_programs(
    cfg: NavrlConfig, config_path: str | Path, iterations: int | None = None
) -> list[Program]:
    """The programs of ``cfg.fleet.roles``: router, inference servers, workers, learner.

    Each loads ``config_path``; clients connect to ``fleet.router``, the router also to
    each of ``fleet.router_connect``. Names and ids carry ``fleet.host`` as a prefix.

    Raises:
        ValueError: An input setting that a selected role needs is empty.
    """
    from rl_service.app.fleet.preflight import ROLE_INPUTS

    f = cfg.fleet
    need = {name: role for role in f.roles for name, _ in ROLE_INPUTS.get(role, ())}
    missing = [
        k for k in ("sft_checkpoint", "tokenizer", "pool") if k in need and not getattr(f, k)
    ]
    if missing:
        raise ValueError(f"fleet: set {', '.join('fleet.' + k for k in missing)} to launch")
    pre = f"{f.host}-" if f.host else ""
    run = Path(f.run_dir).resolve()
    conf = Path(config_path).resolve()
    wait = router_wait_s(f.startsecs)
    progs = []
    if "router" in f.roles:
        argv = router_argv(f.router, f.router_connect, conf)
        progs.append(Program(f"{pre}router", argv, 1, "true", "router"))
    sft = str(Path(f.sft_checkpoint).resolve()) if f.sft_checkpoint else ""
    if "infer" in f.roles:
        for i in range(f.num_infer_servers):
            name = f"{pre}infer{i}"
            floor = run / "servers" / f"{name}.floor.json"  # kept across its restarts
            argv = infer_server_argv(name, sft, f.router, conf, router_wait=wait, floor_file=floor)
            progs.append(Program(name, argv, 10, "true", "infer"))
    if "workers" in f.roles:
        tokenizer = str(Path(f.tokenizer).resolve())
        for i in range(f.num_sim_workers):
            name = f"{pre}worker{i}"
            argv = sim_worker_argv(name, tokenizer, f.router, conf, router_wait=wait)
            progs.append(Program(name, argv, 20, "true", "workers"))
    if "learner" in f.roles:
        pool = Path(f.pool).resolve()
        learner = learner_argv(
            run, sft, pool, f.router, conf, router_wait=wait, id=f"{pre}learner0",
            iterations=iterations,
        )  # fmt: skip
        # LEARNER_STARTSECS: a tiny run can end (exit 0) within fleet.startsecs, which
        # supervisord would count as a failed start and restart (a new epoch each time)
        progs.append(
            Program(f"{pre}learner", learner, 30, "unexpected", "learner", LEARNER_STARTSECS)
        )
    return progs
