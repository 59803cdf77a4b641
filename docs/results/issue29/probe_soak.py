"""The soak's fleet with the learner under ``probe_learner.py`` (issue 29: the learner's RSS).

Usage::

    python docs/results/issue29/probe_soak.py ROOT MINUTES [probe options...]
        [--env K=V ...] [--set KEY=VALUE ...]

Starts what ``navrl bench soak`` starts (:func:`rl_service.app.bench.fleetrun.set_up`: a
router, one inference server, two probe-simulator workers, the learner; tiny preset), but
the learner's argv is ``python probe_learner.py ROOT/probe.jsonl <probe options> --
learner ...``. Runs MINUTES from the first iteration, then SIGINTs the learner (the probe
writes its ``malloc_trim`` line) and stops the fleet. ``--env`` sets variables of the
learner's environment only (``MALLOC_ARENA_MAX=2``...). The soak's own
:class:`~rl_service.app.bench.soak.Sampler` also runs (every 20 s) and its report is
written to ``ROOT/soak.json``.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from rl_service.app.bench.fleetrun import StatusTap, set_up, wait_first_iteration
from rl_service.app.bench.soak import PROCESSES, Sampler
from rl_service.app.fleet.programs import (
    NAVRL,
    infer_server_argv,
    learner_argv,
    router_argv,
    sim_worker_argv,
)

HERE = Path(__file__).resolve().parent


def main() -> int:
    """Run the fleet for MINUTES with the probed learner (module docstring)."""
    root, minutes, *rest = sys.argv[1:]
    env, sets, probe = {}, [], []
    k = 0
    while k < len(rest):
        if rest[k] == "--env":
            key, _, val = rest[k + 1].partition("=")
            env[key] = val
            k += 2
        elif rest[k] == "--set":
            sets.append(rest[k + 1])
            k += 2
        else:
            probe.append(rest[k])
            k += 1
    bench = set_up("probe", root, tuple(sets))
    roles, fleet, (ep,) = bench.roles, bench.fleet, bench.endpoints
    a, c, pub = roles.assets, roles.cfg_path, roles.pub
    fleet.spawn_router(router_argv(ep, config=c))
    try:
        fleet.spawn("infer0", infer_server_argv("infer0", a["policy"], ep, c, pub))
        for w in ("worker0", "worker1"):
            fleet.spawn(w, sim_worker_argv(w, a["tokenizer"], ep, c, pub))
        argv = learner_argv(roles.run, a["policy"], a["pool"], ep, c, pub)
        assert argv[: len(NAVRL)] == list(NAVRL)
        argv = [sys.executable, str(HERE / "probe_learner.py"), str(Path(root) / "probe.jsonl"),
                *probe, "--", *argv[len(NAVRL):]]  # fmt: skip
        fleet.env = {**roles.env, **env}
        learner = fleet.spawn("learner", argv)
        fleet.env = roles.env
        with StatusTap(roles, ep) as tap:
            sampler = Sampler(fleet, tap, roles.run, PROCESSES)
            wait_first_iteration(fleet, roles.run)
            t0 = time.time()
            next_at = t0
            while time.time() - t0 < float(minutes) * 60:
                if fleet.dead() or learner.poll() is not None:
                    raise RuntimeError(f"died: {fleet.dead()}\n{fleet.tail('learner')}")
                time.sleep(max(0.0, next_at - time.time()))
                next_at += 20.0
                sampler.sample(time.time() - t0)
                if sampler.samples % 15 == 0:  # a report so far, in case we are cut off
                    (Path(root) / "soak.json").write_text(json.dumps(sampler.report()))
        (Path(root) / "soak.json").write_text(json.dumps(sampler.report()))
        learner.send_signal(signal.SIGINT)
        try:
            learner.wait(timeout=120)
        except subprocess.TimeoutExpired:
            pass
    finally:
        fleet.stop()
    print(json.dumps(fleet.exit_codes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
