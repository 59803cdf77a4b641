"""``navrl up`` / ``navrl down``: a fleet under supervisord, rendered from the config.

``up`` checks its inputs (:mod:`rl_service.app.fleet.preflight`: files of the right kind for the
roles of this host, codebook hashes, the router's port, no fleet already running there),
then writes ``<run_dir>/supervisord.conf`` from ``deploy/supervisor/*.tmpl`` with the
programs of ``fleet.roles``: the router (``--connect`` to each of ``fleet.router_connect``,
other hosts' routers), ``fleet.num_infer_servers`` inference servers,
``fleet.num_sim_workers`` simulator workers and the learner, each connected to
``fleet.router`` (this host's router), all with autorestart (a restarted learner resumes
from its checkpoint state) and SIGINT as stop signal. With ``fleet.host`` set, program names
and process ids are ``<host>-router``, ``<host>-worker0``, ... so ids are unique across
hosts. ``up`` starts supervisord and waits until every program is RUNNING and has written
its start line (:mod:`rl_service.runtime.startlog`; at most ``fleet.ready_timeout_s``); a program
that exits within ``fleet.startsecs`` ``fleet.startretries`` + 1 times in a row is FATAL, and
``up`` then stops the fleet and fails with the last lines of that program's log.
``down`` shuts supervisord down (each process stops cleanly on SIGINT).

The run id and the fleet key (:mod:`rl_service.app.fleet.keys`): every program of a run
gets the same ``transport.run_id``; ``up`` writes it to ``<run_dir>/run_id`` and the resolved
config every program loads to ``<run_dir>/fleet_resolved.yaml``. A host without the learner
must be given the learner's host's run id (``--set transport.run_id=$(cat <run_dir>/run_id)``
of that host), its fleet key and the learner's public key (``--set
transport.learner_public_key=$(cat <run_dir>/learner.pub)``: only the learner's own key pair,
in its run folder, signs weights and jobs; :func:`rl_service.app.fleet.keys
.learner_public_key`). Logs are per run: ``<run_dir>/logs/<run_id>/<program>.log``
(``logs/supervisord.log`` is the supervisor's own, of every ``up`` in the folder). The key
reaches each program through the key shim, ``python -m rl_service.app.fleet.launch ENV_NAME
KEY_FILE -- COMMAND...`` (:func:`rl_service.app.fleet.keys.exec_with_key`), never through
supervisord.conf (:mod:`rl_service.app.fleet.supervisord`).

``fleet.startsecs`` (default 10 s) must outlast a program's start-up, so that a crash in it is
a failed start. Measured with the tiny fleet's five programs started at once by ``navrl up``,
each one's CPU time read from ``/proc`` when its start line appears: 1.5 CPU-s for an
inference server, 1.6 for a worker, 2.5 for the learner (imports of torch and MuJoCo,
checkpoint loads, the session); about 8 CPU-s in all, so ~4-5 s of wall time on an idle
2-core host, and 10 s leaves twice that. On a loaded host the same start-ups take longer
(9-37 s from spawn at a load average of 11-13 on this 2-core machine): raise
``fleet.startsecs`` there. Clients wait for the router at most half of it
(``--router-wait``), so a missing router is a failed start (retried, then FATAL), not a
restart loop.

Offers:
    up, run_learner (up, wait for the learner to finish, down), learner_state, RESOLVED,
    START_MARK. The programs are :mod:`.programs`, supervisord :mod:`.supervisord`, keys and
    run ids :mod:`.keys`.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

from rl_service.app.fleet.keys import (
    KEY_FILE,
    RUN_ID_FILE,
    check_fleet_key,
    exec_with_key,
    fleet_key,
    learner_public_key,
    log_dir,
    resolve_run_id,
)
from rl_service.app.fleet.programs import fleet_programs
from rl_service.app.fleet.supervisord import (
    FleetError,
    down,
    fatal_error,
    program_states,
    render_programs,
    start_programs,
    wait_running,
)
from rl_service.config import NavrlConfig, dump_config

__all__ = ["RESOLVED", "START_MARK", "learner_state", "run_learner", "up"]

RESOLVED = "fleet_resolved.yaml"  # in the run folder: the config every program loads
# what each role's log says once its start-up is over (rl_service.runtime.startlog; the
# router's own)
START_MARK = {
    "router": "navrl router listening on",
    "infer": ": started (",
    "workers": ": started (",
    "learner": ": started (",
}


def up(
    cfg: NavrlConfig, config_path: str | Path, iterations: int | None = None, wait: bool = True
) -> Path:
    """Check the inputs, render the config into the run folder, start supervisord.

    Writes ``<run_dir>/run_id`` and ``<run_dir>/fleet_resolved.yaml`` (``cfg`` with its run
    id: what every program loads; ``config_path`` is named in its header). With ``wait``,
    returns once every program is RUNNING and has written its start line (see
    :func:`wait_running`). Returns the conf path.

    Raises:
        ValueError: An input check failed (:func:`rl_service.app.fleet.preflight.check_inputs`), a
            run id or fleet key that cannot be used (:func:`resolve_run_id`,
            :func:`check_fleet_key`), or a path supervisord would misread; nothing is
            started.
        FleetError: A program went FATAL (the fleet is stopped again; the error holds the
            last lines of its log) or supervisord did not start.
    """
    from rl_service.app.fleet.preflight import check_inputs

    f = cfg.fleet
    check_inputs(cfg)
    run_id = resolve_run_id(cfg)
    cfg = replace(cfg, transport=replace(cfg.transport, run_id=run_id))
    run = Path(f.run_dir).resolve()
    env_name = cfg.transport.shared_key_env
    key = fleet_key(run, env_name, generate="learner" in f.roles)
    check_fleet_key(key, env_name)
    public = learner_public_key(cfg)  # the learner's key pair: only it signs weights, jobs
    cfg = replace(cfg, transport=replace(cfg.transport, learner_public_key=public))
    resolved = run / RESOLVED
    programs = fleet_programs(cfg, resolved, iterations)
    logs = log_dir(run, run_id)
    render_programs(run, programs, env_name, run / KEY_FILE, logs=logs)  # refuse before writing
    run.mkdir(parents=True, exist_ok=True)
    (run / RUN_ID_FILE).write_text(run_id + "\n")
    resolved.write_text(
        f"# written by `navrl up {config_path}`: the config every program of run {run_id} "
        "loads\n" + dump_config(cfg)
    )
    logs.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    for p in programs:  # a resumed run's logs go on in the same files: mark each start
        with (logs / f"{p.name}.log").open("a") as log:
            log.write(f"--- navrl up {stamp}: run {run_id}, program {p.name} ---\n")
    path = start_programs(
        run, programs, env_name, key, logs=logs, startsecs=f.startsecs,
        startretries=f.startretries,
    )  # fmt: skip
    if wait:
        try:
            names, marks = (
                [p.name for p in programs],
                {p.name: START_MARK[p.role] for p in programs},
            )
            wait_running(
                run, names, f.startsecs, f.startretries, ready=marks, timeout_s=f.ready_timeout_s
            )
        except FleetError:
            down(run)
            raise
    return path


def learner_state(run_dir: str | Path, name: str = "learner") -> str:
    """The supervisord state of the learner program ``name`` of a run folder (RUNNING, ...)."""
    try:
        info = program_states(run_dir).get(name)
    except FleetError:
        return "UNKNOWN"
    return info["statename"] if info else "UNKNOWN"


def run_learner(cfg: NavrlConfig, config_path: str | Path, on_poll=None, poll_s: float = 5.0):
    """``up`` the fleet, wait until its learner has exited (its iterations done), ``down``.

    Args:
        cfg: The resolved fleet config (``fleet.run_dir`` holds the run; it must run the
            learner).
        config_path: The config file ``cfg`` came from (named in the resolved config).
        on_poll: Called with no argument every ``poll_s`` (progress lines).
        poll_s: Seconds between polls of supervisord.

    Raises:
        FleetError: A program went FATAL at start, or the learner did later (it kept
            crashing; its log is in the run folder).
    """
    run = Path(cfg.fleet.run_dir)
    name = f"{cfg.fleet.host}-learner" if cfg.fleet.host else "learner"
    up(cfg, config_path)
    try:
        while True:
            time.sleep(poll_s)  # the learner exits when done; supervisord reports it EXITED
            if on_poll is not None:
                on_poll()
            state = learner_state(run, name)
            if state == "FATAL":
                info = program_states(run)[name]
                raise fatal_error(info, cfg.fleet.startsecs, cfg.fleet.startretries)
            if state == "EXITED":
                return
    finally:
        down(run)


if __name__ == "__main__":  # the key shim of every supervised program (see keys)
    exec_with_key(sys.argv[1:])
