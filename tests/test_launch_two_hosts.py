"""Two hosts of ``navrl up`` on loopback: host A's learner, host B's workers (slow).

Host B is given host A's run id and its learner's public key, as deploy/README.md says;
tests/test_multihost.py runs the same split in network namespaces by default.
"""

from __future__ import annotations

import time

import pytest

from rl_service.app.fleet.keys import RUN_ID_FILE, log_dir
from rl_service.app.fleet.launch import learner_state, up
from rl_service.app.fleet.supervisord import FleetError, down, program_states
from rl_service.net.transport import free_port
from tests.fleet import up_cfg


@pytest.mark.slow  # tests/test_multihost.py runs the same split in namespaces by default
@pytest.mark.usefixtures("key_env")
def test_two_hosts_on_loopback_run_an_iteration_on_host_b_workers(assets, short_dir):
    """Host A (router, inference server, learner) and host B (its router joined to A's, two
    workers) as two fleets of ``navrl up``; B takes A's run id; every job runs on B."""
    import json

    a_run, b_run = short_dir / "a", short_dir / "b"
    pa, pb = free_port(), free_port()
    a = up_cfg(
        assets, a_run, "fleet.roles=[router, infer, learner]", "fleet.host=ha",
        f"fleet.router=tcp/127.0.0.1:{pa}", "learner.checkpoint_every=1",
        "learner.grpo.decisions_per_episode=4",
    )  # fmt: skip
    up(a, "a.yaml", iterations=1)
    run_id = (a_run / RUN_ID_FILE).read_text().strip()
    public = (a_run / "learner.pub").read_text().strip()  # B's workers check A's jobs with it
    b = up_cfg(
        assets, b_run, "fleet.roles=[router, workers]", "fleet.host=hb",
        f"fleet.router=tcp/127.0.0.1:{pb}", f"fleet.router_connect=[tcp/127.0.0.1:{pa}]",
        f"transport.run_id={run_id}", "fleet.num_sim_workers=2",
        f"transport.learner_public_key={public}",
    )  # fmt: skip
    try:
        up(b, "b.yaml")
        assert sorted(program_states(b_run)) == ["hb-router", "hb-worker0", "hb-worker1"]
        deadline = time.monotonic() + 150
        while learner_state(a_run, "ha-learner") == "RUNNING" and time.monotonic() < deadline:
            time.sleep(0.5)  # the learner exits after its one iteration
        logs = log_dir(a_run, run_id)
        assert learner_state(a_run, "ha-learner") == "EXITED", (logs / "ha-learner.log").read_text()
        rows = [json.loads(x) for x in (a_run / "metrics.jsonl").read_text().splitlines()]
        assert [r["iteration"] for r in rows] == [1] and rows[0]["episodes"] == 2 * 2
        assert "workers" not in a.fleet.roles  # so B's workers ran every episode
        for w in ("hb-worker0", "hb-worker1"):
            log = (log_dir(b_run, run_id) / f"{w}.log").read_text()
            assert f"navrl sim-worker {w}: started (" in log and f"run {run_id}," in log
            assert f"connected to tcp/127.0.0.1:{pb}" in log  # its own host's router
    finally:
        for run in (b_run, a_run):
            try:
                down(run, timeout_s=30)
            except (FleetError, FileNotFoundError):
                pass
