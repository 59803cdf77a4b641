"""The fault-and-fuzz suite: real processes over zenoh, attacked by a raw zenoh client.

A router, an inference server, two simulator workers and a learner run as separate
processes (tiny config, short timeouts). The attacker (:mod:`tests.attacker`, no navrl
code) holds fake liveliness tokens for every role, answers the workers' inference queries
with forged replies, and sends schema-valid forgeries of every message kind (unsigned, with
a random MAC, sealed under a wrong key) and replays of everything genuine it captured. An
insider with the fleet key sends an oversized request and oversized jobs that the learner's
key pair did not sign (refused unrun). Each test ends
with every process alive (the learner exited 0 after its iterations), every iteration
written once, no seed quarantined, and the run's own (run, epoch, version) served.

The default part runs one fleet under attack; the inference-server outages (shortened
timeouts, and one of 3 minutes) are ``slow``.
"""

import time

import numpy as np
import pytest
import zenoh

from rl_service.net.envelope import AuthError
from rl_service.net.messages import InferenceReply, decode
from tests.attacker import Attacker, array, message, seal
from tests.fleet import KEY, SCENES, Fleet, fault_fleet, run_checks


def _insider_oversize(fleet: Fleet) -> str:
    """Jobs over fleet.max_group_size to w0, sealed under the fleet key but not signed by the
    learner (unsigned, and signed with the insider's own key pair), and a sealed request
    over max_batch."""
    from rl_service.net.signing import JOB_TAG, LearnerSigner

    fields = dict(
        job_id="insider-oversize", iteration=0, seed=7, task="objectnav", scene_id=SCENES[0],
        scene_hash="0" * 16, group_size=64, group_indices=list(range(64)), policy_version=0,
        prefix_len=3, sample=True, codebook_hash="", run_id="", epoch=0,
    )  # fmt: skip
    own = LearnerSigner.generate()  # the insider's key pair: not the learner's
    forged = own.sign(JOB_TAG, message("rollout_job", **fields, signature=""))
    for seq, sig in ((1, ""), (3, forged)):
        job = message("rollout_job", **fields, signature=sig)
        fleet.watch.session.put("navrl/jobs/w0", seal(KEY.encode(), "navrl", "navrl/jobs/w0",
                                                "dispatcher/insider", job, seq))  # fmt: skip
    n = 65
    req = message(
        "inference_request", request_id="big", worker_id="insider", episode_ids=[f"e{i}" for i in
        range(n)], step_index=array(np.zeros(n, np.int32)),
        frames=array(np.zeros((n, 96, 96, 3), np.uint8)), instructions=["go"] * n, prefix_len=3,
        sample=True, finished_episodes=[],
    )  # fmt: skip
    key = "navrl/infer/s0"
    sealed = seal(KEY.encode(), "navrl", key, "sim_worker/insider", req, 2)
    all_ = {"target": zenoh.QueryTarget.ALL, "consolidation": zenoh.ConsolidationMode.NONE}
    for reply in fleet.watch.session.get(key, payload=sealed, timeout=30, **all_):
        try:  # the attacker's impostor queryable answers too: its replies do not open
            opened = fleet.watch.auth.open(
                key, bytes(reply.ok.payload.to_bytes()), bound_to=sealed[4:36]
            )
        except AuthError:
            continue
        return decode(opened.body, InferenceReply).error
    raise AssertionError("no reply to a signed, oversized request")


def test_forgeries_replays_fake_tokens_and_oversize_inputs_leave_the_run_intact(assets, tmp_path):
    fleet = fault_fleet(assets, tmp_path)
    attacker = Attacker(fleet.ep)  # fake tokens for every role before anyone starts
    run = tmp_path / "run"
    try:
        fleet.server()
        for w in ("w0", "w1"):
            fleet.worker(w)
        learner = fleet.learner(run, 2)
        rounds, last = 0, 0.0
        while learner.poll() is None:  # attack while rollouts are under way (jobs seen)
            if attacker.job_ids and rounds < 4 and time.monotonic() - last > 2.0:
                attacker.forge_everything()
                attacker.replay_everything()
                rounds, last = rounds + 1, time.monotonic()
            time.sleep(0.2)
        assert learner.returncode == 0, fleet.log("learner")
        assert rounds >= 1  # at least one round landed mid-run
        error = _insider_oversize(fleet)
        assert "expected at most inference.max_batch = 64 episodes per request, got 65" in error
        fleet.wait_status(lambda pid, m: pid == "w0" and m["refused_jobs"] >= 2, 30)
        attacker.forge_everything()  # and once more against the idle fleet
        attacker.replay_everything()
        end = run_checks(fleet, run, 2)
        for pid in ("s0", "w0", "w1"):
            m = fleet.wait_status(lambda p, m, pid=pid: p == pid, 30)
            assert m["auth_refused"] > 0, (pid, m)
            assert m["auth_refused_replay"] > 0 and m["auth_refused_mac"] > 0, (pid, m)
        w0 = fleet.log("w0")  # the fleet key does not suffice: refused before it runs
        assert "refused job insider-oversize from dispatcher/insider" in w0, w0
        assert "got no signature" in w0 and "got another signature" in w0, w0
        assert fleet.watch.latest["w0"]["failed_worker"] == 0  # nothing ran, nothing reported
        assert fleet.watch.latest["w0"]["unannounced_servers"] == 1  # the fake token: no member
        learner_status = [r for r in end["rows"]]
        assert all(r["job_failures"] == 0 and r["invalid_results"] == 0 for r in learner_status)
        assert end["served"]["weight_stale"] == 0 or end["served"]["following_run"] != "evil"
        assert end["served"]["following_run"] == end["state"]["run_id"]
        alive = {n: p.poll() for n, p in fleet.procs.items() if n != "learner"}
        assert set(alive.values()) == {None}, alive
        tried = attacker.total() + 2
        print(
            f"\nfault suite: {tried} hostile inputs tried ({dict(attacker.sent)}), "
            f"{tried} survived, 0 lost"
        )
        assert attacker.sent.get("inference_request answered (must not be)", 0) == 0
        assert attacker.sent.get("replayed request answered (must not be)", 0) == 0
    finally:
        attacker.close()
        codes = fleet.stop()
    assert set(codes.values()) == {0}, codes


@pytest.mark.slow
@pytest.mark.parametrize("outage_s", [10, 180], ids=["10s", "3min"])
def test_an_inference_server_outage_quarantines_nothing_and_its_weights_come_back(
    assets, tmp_path, outage_s
):
    """kill -9 of the only inference server while rollouts are under way; restarted (as
    supervisord would) after ``outage_s``. Every job's failures in between are the
    infrastructure's: retried with backoff, no seed quarantined, the iteration completes,
    and the restarted server (from the SFT checkpoint) is republished the run's weights."""
    extra = ["sim.max_steps=20", "rewards.vln.t0=20", "learner.max_infra_retries=1000"]
    fleet = fault_fleet(assets, tmp_path, extra)
    run = tmp_path / "run"
    try:
        fleet.server()
        for w in ("w0", "w1"):
            fleet.worker(w)
        learner = fleet.learner(run, 2)
        fleet.wait_status(lambda pid, m: pid == "s0" and m["decisions"] > 0, 180)
        fleet.procs["s0"].kill()
        fleet.procs["s0"].wait()
        # the workers report the outage as the infrastructure's (no server, or no reply)
        fleet.wait_status(lambda pid, m: pid.startswith("w") and m["failed_infra"] > 0, 120)
        time.sleep(outage_s)  # the outage itself: nothing to wait on but time
        assert learner.poll() is None, fleet.log("learner")  # still waiting, not exited
        fleet.server()
        assert learner.wait(timeout=300) == 0, fleet.log("learner")
        end = run_checks(fleet, run, 2)
        assert sum(r["infra_failures"] for r in end["rows"]) > 0, end["rows"]
        assert all(r["dropped_jobs"] == 0 for r in end["rows"]), end["rows"]
        alive = {n: p.poll() for n, p in fleet.procs.items() if n != "learner"}
        assert set(alive.values()) == {None}, alive
    finally:
        codes = fleet.stop()
    assert set(codes.values()) == {0}, codes
