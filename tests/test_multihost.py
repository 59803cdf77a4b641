"""Two hosts for real: separate supervised fleets in two network namespaces, a link cut, a rejoin.

Host A (namespace ``a``, 10.77.0.1) runs ``navrl up`` of a host config with its router, the
learner, the inference server and one simulator worker; host B (namespace ``b``, 10.77.0.2)
runs ``navrl up`` of a config with only a router connected to A's (listening on B's loopback:
nothing connects in to B) and two workers. The
hosts share nothing but the veth link between them and the files the recipe of
deploy/README.md copies (the fleet key, the tokenizer, host A's run id). The pool's two
scenes both belong, by rendezvous hashing over all three workers, to B's workers, so every
job goes to B while B is reachable, and to A's worker only when B is cut off.

The test follows the recipe, then: iterations complete with every job on B's workers;
the link is cut (B's end down: host B loses its network, A sees no carrier) right after an
iteration's jobs went to B; they are re-dispatched to A's worker; the link comes back and
B's workers get jobs again. Nothing is lost or counted twice: every iteration is in
metrics.jsonl once with all its episodes, nothing dropped, no seed quarantined. It measures
the round trip of a worker's inference request (one step of its group) from each host to
host A (the cross-host hop per decision), the time from the cut to the re-dispatch, and from
the restore to B's rejoin, into
``<tmp>/multihost_measurements.json`` (printed: ``pytest -s``).

Why a worker on A and not a third namespace: the learner and the inference server are on
A, so A is the side that keeps working when the link goes; a worker there is the fleet's
own failover target (the recipe's host A has workers too), and a third host would cost a
namespace, a router and a link for no behaviour the test does not already show.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from learner.grpo.dispatcher import rendezvous_owner
from rl_service.config import load_config
from tests.fleet import scene_hash, tiny_sft, tiny_tokenizer, write_pool
from tests.netns import ADDR_A, TwoHosts, Watch, in_ns, netns_unavailable

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "deploy" / "configs"
PY = sys.executable  # the venv's python: `ip netns exec` keeps the environment, not PATH's venv
WHY = netns_unavailable()
pytestmark = pytest.mark.skipif(bool(WHY), reason=f"no network namespaces here: {WHY}")

WORKERS_A = ("hosta-worker0",)
WORKERS_B = ("hostb-worker0", "hostb-worker1")
NETEM_MS = 5.0  # ms: a delay on B's end of the link, where tc netem is there to add it
ITERATIONS = 100_000  # the learner's budget: never reached, the test stops the learner
PORT = 7447  # each namespace has its own ports: the recipe's port, free in every run
# the test's own timings: a member lost after 2 s of silence (default 10); everything else is
# the recipe's (a cut-off worker's inference request is given up after its 10 s: a loaded
# machine's server can take seconds a request: at 4 s every job failed at load 12)
FAST = {"transport": {"announce_every_s": 0.5, "member_timeout_s": 2.0}}
WAIT_S = 180  # s: the deadline of each wait on the fleet's messages; only a failure waits it out


def b_scenes() -> list[str]:
    """Two scenes owned, over all three workers, one by each of B's workers."""
    from sim_worker.scenes import scene_ids

    every = set(WORKERS_A + WORKERS_B)
    picked: dict[str, str] = {}
    for s in scene_ids("train", 60):
        owner = rendezvous_owner(scene_hash(s), every)
        if owner in WORKERS_B and owner not in picked:
            picked[owner] = s
    assert len(picked) == 2, picked
    return [picked[w] for w in WORKERS_B]


def _assets(d: Path, cfg) -> None:
    """Host A's inputs: tokenizer, a random tiny SFT checkpoint, a pool of B's two scenes."""
    tok = tiny_tokenizer(d / "rvq.safetensors")
    tiny_sft(d / "sft.safetensors", tok.codebook_hash, cfg)
    write_pool(d / "pool.json", b_scenes(), seeds=range(1, 9))


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def _host_config(name: str, run: Path, fleet: dict, transport: dict | None = None) -> Path:
    """deploy/configs/multihost_<name>.yaml with this run's folder and files, in ``run``."""
    data = yaml.safe_load((CONFIGS / f"multihost_{name}.yaml").read_text())
    data = _merge(data, {**FAST, "fleet": {"run_dir": str(run), **fleet}})
    data = _merge(data, {"transport": transport or {}})
    path = run / f"host_{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    load_config(path)  # the file is a valid config
    return path


def _navrl(ns: str, env: dict, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        in_ns(ns, [PY, "-m", "rl_service.app.cli", *args]),
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _status_until(ns: str, env: dict, cfg: Path, names, tries: int = 8) -> str:
    """``navrl status --seconds 3`` in ``ns`` again until it listed every name (or ``tries``)."""
    seen = ""
    for _ in range(tries):
        status = _navrl(ns, env, "status", "--config", str(cfg), "--seconds", "3")
        assert status.returncode == 0, status.stderr
        seen += status.stdout
        if all(n in seen for n in names):
            break
    return seen


def _tails(*runs: Path) -> str:
    out = []
    for run in runs:
        for log in sorted((run / "logs").rglob("*.log")):
            out.append(f"--- {log}\n{log.read_text()[-1500:]}")
    return "\n".join(out)


def _supervisorctl(run: Path, *args: str) -> str:
    conf = str(run / "supervisord.conf")
    argv = [PY, "-m", "supervisor.supervisorctl", "-c", conf, *args]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    return done.stdout + done.stderr


def _tool(ns: str, env: dict, log, name: str, cfg: Path, router: str) -> Watch:
    """``python -m tests.netns NAME`` inside ``ns``, a client of ``router``, once it is ready."""
    argv = [PY, "-m", "tests.netns", name, "--config", str(cfg), "--connect", router]
    return Watch(in_ns(ns, argv), env, log)


def _hop(probes: dict[str, Watch], blocks: int = 15, n: int = 20) -> dict[str, dict]:
    """Round trips (s) of each probe, ``blocks`` blocks of ``n`` taken in turn.

    In turn, so a burst of the machine's load hits every probe alike.
    """
    out = {h: {"rtt_s": [], "errors": 0} for h in probes}
    for _ in range(blocks):
        for h, probe in probes.items():
            start = len(probe.records)
            probe.send(str(n))
            rec = probe.wait(lambda r: r["kind"] == "rtts", 60, start=start)
            out[h]["rtt_s"] += rec["rtt_s"]
            out[h]["errors"] += rec["errors"]
            out[h]["request_bytes"] = rec["request_bytes"]
    for h, got in out.items():
        assert len(got["rtt_s"]) == blocks * n, (h, got["errors"])
    return out


def _per_decision_wait(watch: Watch, worker: str, since: float, until: float) -> float | None:
    """A worker's inference wait per decision between two status records in [since, until]."""
    recs = watch.select(
        lambda r: r["kind"] == "status" and r["id"] == worker and since <= r["t"] <= until
    )
    if len(recs) < 2:
        return None
    first, last = recs[0]["metrics"], recs[-1]["metrics"]
    decisions = last["decisions"] - first["decisions"]
    if decisions <= 0:
        return None
    return (last["infer_wait_s"] - first["infer_wait_s"]) / decisions


@pytest.mark.slow(
    reason="two supervised fleets, a link cut and a rejoin, and the hop's round trips: about "
    "2 min under load (113 s at load 10 on 2 cores); the default run keeps the two-host fleet "
    "in namespaces through ACL routers (test_acl) and a router cut with re-dispatch (the short "
    "chaos run)"
)
def test_two_hosts_cut_link_redispatch_and_rejoin(tmp_path):
    t0 = time.monotonic()
    phases: dict[str, float] = {}  # seconds since the start, per step

    def mark(name: str) -> None:
        phases[name] = round(time.monotonic() - t0, 2)

    hosts = TwoHosts()
    run_a, run_b = tmp_path / "hosta", tmp_path / "hostb"
    run_a.mkdir()
    run_b.mkdir()
    tools: list[Watch] = []
    names = ("watch", "echo", "probe_a", "probe_b", "watch_b")
    logs = [open(tmp_path / f"{n}.log", "w") for n in names]
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    env.pop("NAVRL_FLEET_KEY", None)  # each host's key is its run folder's fleet.key
    try:
        # --- the recipe, step 1: host A's inputs and config --------------------------------
        router_a, router_b = f"tcp/{ADDR_A}:{PORT}", f"tcp/127.0.0.1:{PORT}"  # B's: loopback
        inputs = {k: str(run_a / f) for k, f in (("sft_checkpoint", "sft.safetensors"),
                  ("tokenizer", "rvq.safetensors"), ("pool", "pool.json"))}  # fmt: skip
        cfg_a = _host_config("a", run_a, {"router": router_a, **inputs}, {"connect": [router_a]})
        _assets(run_a, load_config(cfg_a))
        # step 2: start host A (its `navrl up` makes the fleet key and the run id) ---------
        # iterations without an end in sight: the test stops the learner itself (a budget of
        # 60 can run out before B's rejoin where iterations are fast: 6-step episodes)
        up_a = subprocess.Popen(
            in_ns(hosts.a, [PY, "-m", "rl_service.app.cli", "up", str(cfg_a),
                            "--iterations", str(ITERATIONS)]),
            env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        deadline = time.monotonic() + 60
        while not (run_a / "run_id").is_file() and up_a.poll() is None:
            assert time.monotonic() < deadline, "host A's navrl up wrote no run_id in 60 s"
            time.sleep(0.05)  # a file, not a message: nothing to wait on but the file system
        # step 3: copy to host B the tokenizer, the fleet key and A's run id (B needs
        # neither the checkpoint nor the pool); start host B ---------------------------------
        run_id = (run_a / "run_id").read_text().strip()
        key = (run_a / "fleet.key").read_bytes()
        fd = os.open(run_b / "fleet.key", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.write(fd, key)
        os.close(fd)
        (run_b / "rvq.safetensors").write_bytes((run_a / "rvq.safetensors").read_bytes())
        tokenizer_b = str(run_b / "rvq.safetensors")
        cfg_b = _host_config(
            "b",
            run_b,
            {"router": router_b, "router_connect": [router_a], "tokenizer": tokenizer_b},
            {"connect": [router_b]},
        )
        public = (run_a / "learner.pub").read_text().strip()  # the learner's, like the run id
        up_b = _navrl(
            hosts.b, env, "up", str(cfg_b), "--set", f"transport.run_id={run_id}",
            "--set", f"transport.learner_public_key={public}",
        )  # fmt: skip
        said_a = up_a.communicate(timeout=60)[0]
        assert up_a.returncode == 0, said_a + _tails(run_a)
        assert up_b.returncode == 0, up_b.stdout + up_b.stderr + _tails(run_b)
        mark("both_up")
        env_t = {**env, "NAVRL_FLEET_KEY": key.decode().strip()}  # the test's own clients
        res_a, res_b = run_a / "fleet_resolved.yaml", run_b / "fleet_resolved.yaml"  # + run id
        watch = _tool(hosts.a, env_t, logs[0], "watch", res_a, router_a)
        tools.append(watch)
        tools.append(_tool(hosts.a, env_t, logs[1], "echo", res_a, router_a))  # for the probes
        watch_b = _tool(hosts.b, env_t, logs[4], "watch", res_b, router_b)  # B's side of the link
        tools.append(watch_b)

        def is_(kind, **kw):
            return lambda r: r["kind"] == kind and all(r.get(k) == v for k, v in kw.items())

        def learner_at(it: int, timeout: float = WAIT_S) -> dict:
            return watch.wait(
                lambda r: (
                    r["kind"] == "status"
                    and r["role"] == "learner"
                    and r["metrics"].get("iteration", 0) >= it
                ),
                timeout,
            )

        # step 4: host B joined: `navrl status` on A lists B's workers, and an iteration
        # runs wholly on them ----------------------------------------------------------------
        # each program publishes status every few seconds (a worker between jobs, later
        # under load): listen until every awaited name was listed, not for one fixed window
        seen = _status_until(hosts.a, env, cfg_a, WORKERS_B)
        assert all(w in seen for w in WORKERS_B), seen
        seen = _status_until(hosts.b, env, cfg_b, ("hosta-infer0",))
        assert "hosta-infer0" in seen, seen  # the same fleet, through B's router

        # the first iteration whose B x G = 4 group members the watcher saw come back, all
        # from B's two workers: a wait on the results themselves, whatever iteration the
        # learner is at when the watcher comes up (on a quiet machine it can be past
        # iteration 14 by then; counting from iteration 1 then found none in its records)
        def whole_on_b(r: dict) -> bool:
            if r["kind"] != "result" or r["worker"] not in WORKERS_B:
                return False
            got = watch.select(is_("result", iteration=r["iteration"]))
            members = {(x["job_id"], x["group_index"]) for x in got}
            return len(members) == 4 and {x["worker"] for x in got} == set(WORKERS_B)

        try:
            full = watch.wait(whole_on_b, WAIT_S)["iteration"]  # wire iteration: metrics row + 1
        except TimeoutError as exc:
            raise AssertionError(
                f"{exc}: no iteration wholly on B; results {watch.select(is_('result'))[-12:]}"
                f"\n{_tails(run_a, run_b)}"
            ) from None
        mark("iteration_on_b")

        # --- cut the link right after the next iteration's jobs went to B ----------------
        job_b = watch.wait(
            lambda r: r["kind"] == "job" and r["worker"] in WORKERS_B and r["iteration"] > full,
            WAIT_S,
            start=len(watch.records),
        )
        # B's workers have the job: B's own watcher, a client of B's router as they are, got
        # it from that router (no fixed wait; a group then takes them ~1 s)
        watch_b.wait(
            lambda r: r["kind"] == "job" and r["job_id"] == job_b["job_id"]
            and r["worker"] == job_b["worker"],
            WAIT_S,
        )  # fmt: skip
        cut_at = len(watch.records)
        t_cut = time.time()
        hosts.cut()
        mark("cut")

        def to_b(job_id: str) -> bool:
            return bool(watch.select(lambda r: r["kind"] == "job" and r["job_id"] == job_id
                                     and r["worker"] in WORKERS_B))  # fmt: skip

        # the re-dispatch is a job sent to B, sent again to A: on the wire, not by iteration
        # (B may finish a short job before the link goes; then the next one is re-sent)
        redispatched = watch.wait(
            lambda r: r["kind"] == "job" and r["worker"] in WORKERS_A and to_b(r["job_id"]),
            WAIT_S,
            start=cut_at,
        )
        cut_it = redispatched["iteration"]
        mark("redispatched")

        # --- restore once the cut iteration's groups are all back, the re-sent ones from A --
        def resent_now() -> set[tuple[str, int]]:
            return {
                (r["job_id"], g)
                for r in watch.select(lambda r: r["kind"] == "job" and r["iteration"] == cut_it
                                      and r["worker"] in WORKERS_A and to_b(r["job_id"]))
                for g in r["group_indices"]
            }  # fmt: skip

        def back_from_a() -> set[tuple[str, int]]:
            rows = watch.select(is_("result", iteration=cut_it))
            return {(x["job_id"], x["group_index"]) for x in rows if x["worker"] in WORKERS_A}

        try:
            cut_done = watch.wait(
                lambda r: r["kind"] == "result" and r["iteration"] == cut_it
                and len({(x["job_id"], x["group_index"]) for x in watch.select(
                    is_("result", iteration=cut_it))}) == 4
                and resent_now() <= back_from_a(),
                WAIT_S,
            )  # fmt: skip
        except TimeoutError as exc:
            raise AssertionError(
                f"{exc}: re-sent {sorted(resent_now())}, back from A {sorted(back_from_a())}\n"
                f"{_tails(run_a, run_b)}"
            ) from None
        resent = resent_now()
        cut_results = watch.select(lambda r: r["kind"] == "result" and r["iteration"] == cut_it
                                   and r["t"] <= cut_done["t"])  # fmt: skip
        assert resent and resent <= back_from_a(), cut_results  # the re-sent groups ran on A
        t_restore = time.time()
        hosts.restore()
        mark("restored")
        back = watch.wait(lambda r: r["kind"] == "announce" and r["id"] in WORKERS_B
                          and r["t"] > t_restore, WAIT_S)  # fmt: skip
        mark("b_announced_again")
        rejob = watch.wait(lambda r: r["kind"] == "result" and r["worker"] in WORKERS_B
                           and r["iteration"] > cut_it and r["t"] > t_restore, WAIT_S)  # fmt: skip
        learner_at(rejob["iteration"] + 1)
        mark("iteration_on_b_again")

        # --- stop the learner; on the idle fleet, the hop's round trip from either host ----
        # as an iteration ends (its status record: the update and the checkpoint are behind
        # it), so SIGINT finds it rolling out the next one, not in an update, which at load
        # 11-13 took 13-25 s, past supervisord's 20 s stop wait (SIGKILL, no clean exit)
        watch.wait(is_("status", role="learner"), WAIT_S, start=len(watch.records))
        said = _supervisorctl(run_a, "stop", "hosta-learner")
        assert "stopped" in said, said
        probes = {"a": _tool(hosts.a, env_t, logs[2], "probe", res_a, router_a),
                  "b": _tool(hosts.b, env_t, logs[3], "probe", res_b, router_b)}  # fmt: skip
        tools += probes.values()
        rtt = _hop(probes)
        no_netem = hosts.delay(NETEM_MS)  # where the kernel has netem: the probe sees a delay
        if not no_netem:
            rtt["b_netem"] = _hop({"b": probes["b"]}, blocks=5)["b"]
        mark("probed")
        # --- both hosts down, every program stopped cleanly -----------------------------
        downs = [
            (run, names, subprocess.Popen(
                in_ns(ns, [PY, "-m", "rl_service.app.cli", "down", str(run)]), env=env, cwd=ROOT,
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            ))
            for run, ns, names in (
                (run_b, hosts.b, ("hostb-router", *WORKERS_B)),
                (run_a, hosts.a, ("hosta-router", "hosta-infer0", "hosta-learner", *WORKERS_A)),
            )
        ]  # fmt: skip
        for run, names, proc in downs:
            said = proc.communicate(timeout=90)[0]
            assert proc.returncode == 0, said
            log = (run / "logs" / "supervisord.log").read_text()
            for program in names:
                assert f"stopped: {program} (exit status 0)" in log, log[-2000:]
        mark("down")
    finally:
        for tool in tools:
            tool.close()
        if tools:  # what the watcher saw, for a reader of a failure
            with (tmp_path / "watch.jsonl").open("w") as f:
                f.writelines(json.dumps(r) + "\n" for r in tools[0].records)
        for f in logs:
            f.close()
        for ns, run in ((hosts.b, run_b), (hosts.a, run_a)):
            if (run / "supervisord.pid").is_file():  # a failure above: stop what still runs
                _navrl(ns, env, "down", str(run), timeout=90)
        hosts.close()
    # --- nothing lost or counted twice -------------------------------------------------
    rows = [json.loads(line) for line in (run_a / "metrics.jsonl").read_text().splitlines()]
    its = [r["iteration"] for r in rows]
    assert its == list(range(1, len(rows) + 1)), its  # every iteration once, in order
    assert all(r["episodes"] == 4 and r["dropped_jobs"] == 0 for r in rows), rows
    assert all(r["quarantined"] == 0 for r in rows)
    cut_row = rows[cut_it]  # metrics row cut_it + 1
    assert cut_row["redispatches"] >= 1, cut_row
    state = json.loads((run_a / "learner_state.json").read_text())
    assert state["quarantined"] == [] and state["iteration"] == len(rows)
    # every group member of every iteration whose jobs the watcher saw came back (on an idle
    # machine the learner runs a few iterations before the watcher is up)
    first = min(r["iteration"] for r in watch.select(is_("job")))  # wire iteration, 0-based
    assert first <= cut_it, (first, cut_it)
    results = [r for r in watch.select(is_("result")) if r["iteration"] >= first]
    accepted = {(r["job_id"], r["group_index"]) for r in results}
    assert len(accepted) >= 4 * (len(rows) - first), (first, len(rows), len(accepted))
    # --- the numbers -----------------------------------------------------------------------
    ms = {h: sorted(1000 * x for x in v["rtt_s"]) for h, v in rtt.items()}
    hop = statistics.median(ms["b"]) - statistics.median(ms["a"])  # B's router and the link
    wait_b = _per_decision_wait(watch, WORKERS_B[0], 0, t_cut)
    wait_a = _per_decision_wait(watch, WORKERS_A[0], t_cut, time.time())
    g = load_config(cfg_a).learner.grpo.group_size
    out = {
        "step_rtt_ms_median": {h: statistics.median(v) for h, v in ms.items()},
        "step_rtt_ms_p10": {h: v[int(0.1 * (len(v) - 1))] for h, v in ms.items()},
        "step_rtt_ms_p90": {h: v[int(0.9 * (len(v) - 1))] for h, v in ms.items()},
        "request_bytes": rtt["a"]["request_bytes"],
        "cross_host_ms_per_request": hop,
        "cross_host_ms_per_decision": hop / g,  # a request carries the group's G decisions
        "worker_infer_wait_ms_per_decision": {
            WORKERS_B[0] + " (before the cut)": None if wait_b is None else 1000 * wait_b,
            WORKERS_A[0] + " (after the cut)": None if wait_a is None else 1000 * wait_a,
        },
        "redispatch_after_cut_s": redispatched["t"] - t_cut,
        "announced_again_after_restore_s": back["t"] - t_restore,
        "result_on_b_after_restore_s": rejob["t"] - t_restore,
        "member_timeout_s": FAST["transport"]["member_timeout_s"],
        "rollout_s": {"on_b": rows[full]["rollout_s"], "cut": cut_row["rollout_s"]},
        "iterations": len(rows),
        "cut_iteration": cut_it + 1,
        "redispatches": sum(r["redispatches"] for r in rows),
        "duplicates_in_iteration": sum(r["duplicates"] for r in rows),
        "results_on_the_wire_beyond_one_per_member": len(results) - len(accepted),
        "phases_s": phases,
    }
    if no_netem:
        out["netem"] = f"not measured: tc netem refused ({no_netem})"
    else:
        added = statistics.median(ms["b_netem"]) - statistics.median(ms["b"])
        out["netem"] = {"delay_ms": NETEM_MS, "step_rtt_ms_median_added": added}
    (tmp_path / "multihost_measurements.json").write_text(json.dumps(out, indent=2))
    print("\nmultihost measurements:", json.dumps(out, indent=2))
    assert out["redispatch_after_cut_s"] < 30
    if not no_netem:  # one way delayed: the round trip grows by the delay
        assert 0.8 * NETEM_MS <= out["netem"]["step_rtt_ms_median_added"] <= 3 * NETEM_MS
