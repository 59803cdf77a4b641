"""The fault suite as an insider: sealed garbage on every key, sealed but invalid results.

The attacker of tests/test_fleet_faults.py mostly fails at the envelope. Here it holds the
fleet key (a compromised host's view), so what it sends opens, in the right sender's name,
and reaches each process's decoder and checks: random bytes, a truncated message, short
frames and msgpack that is no map on every key (jobs, results, failures, weights, status,
announcements, an inference query), and results aimed at the learner with wrong shapes, NaN
log-probs, an unknown job id, or naming another worker than the one that sealed them. Each
is refused with a clear log line (or an error reply), and the run ends as an uninterrupted
one: every iteration written once with complete groups, nothing quarantined, the run's own
weights served, every process alive.
"""

import time

from rl_service.net.messages import InferenceReply, decode
from tests.attacker import Attacker
from tests.fleet import KEY, fault_fleet, run_checks


def test_sealed_garbage_and_invalid_results_are_refused_and_the_run_loses_nothing(assets, tmp_path):
    fleet = fault_fleet(assets, tmp_path)
    insider = Attacker(fleet.ep)
    run = tmp_path / "run"
    key = KEY.encode()
    try:
        fleet.server()
        for w in ("w0", "w1"):
            fleet.worker(w)
        learner = fleet.learner(run, 2)
        rounds = 0
        while learner.poll() is None:  # while rollouts are under way: jobs seen in clear
            if insider.job_ids and rounds < 2:
                job_id, it, seed = insider.job_ids[-1]
                insider.insider_results(key, "navrl", job_id, it, seed)
                insider.insider_garbage(key, "navrl")
                rounds += 1
            time.sleep(0.2)
        assert learner.returncode == 0, fleet.log("learner")
        assert rounds == 2
        end = run_checks(fleet, run, 2)  # every iteration once, complete, own weights served
        log = fleet.log("learner")
        for line in (
            "dropped a malformed rollout_result from sim_worker/w0",  # garbage, short frames
            "dropped a malformed job_failure from sim_worker/w0",
            "logprobs: expected finite values, got NaN or inf",  # NaN log-probs
            "logprobs.shape: expected [T, 5], got [2, 4]",  # arrays that disagree
            "frames of [8, 8], expected [96, 96] (H, W)",  # the invalid-result path
            "ignored a result of job no-such-job group 0 from sim_worker/w0",  # unknown id
            "naming worker w0, sealed by sim_worker/w1",  # the wrong sender
        ):
            assert line in log, (line, log)
        # an invalid result is a failed attempt of its job (run again), never a quarantine
        assert sum(r["invalid_results"] for r in end["rows"]) >= 1, end["rows"]
        for wid in ("w0", "w1"):
            whole = (tmp_path / f"{wid}.log").read_text()  # not the tail: under load, infra
            assert "refused a malformed job from learner/learner0" in whole  # retries follow
            m = fleet.wait_status(lambda p, m, wid=wid: p == wid, 30)
            assert m["refused_jobs"] >= 10 and m["failed_seed"] == 0, m  # 5 bodies x 2 rounds
        served = fleet.wait_status(lambda p, m: p == "s0", 30)
        assert served["weight_rejections"] >= 10, served  # sealed garbage on the weights key
        errors = [  # each opened against its arrival: the window is the envelope's, not the run's
            decode(fleet.watch.auth.open("navrl/infer/s0", reply, received=at,
                                         bound_to=req[4:36]).body, InferenceReply).error
            for req, reply, at in insider.insider_replies
        ]  # fmt: skip
        assert errors and all(errors), errors  # every garbage query: an error reply
        assert all(r["dropped_jobs"] == 0 and r["job_failures"] == 0 for r in end["rows"])
        alive = {n: p.poll() for n, p in fleet.procs.items() if n != "learner"}
        assert set(alive.values()) == {None}, alive
        print(f"\ninsider suite: {insider.total()} sealed hostile inputs ({dict(insider.sent)})")
    finally:
        insider.close()
        codes = fleet.stop()
    assert set(codes.values()) == {0}, codes
