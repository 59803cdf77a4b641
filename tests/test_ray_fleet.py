"""``navrl up --launcher ray`` on a local two-node Ray cluster (``ray.cluster_utils.Cluster``).

The head node has the custom resource ``navrl_head`` and runs the router, the inference
server and the learner; the other node has ``navrl_sim`` and runs both simulator workers (the
per-role resources pin them). The tiny fleet trains 2 iterations; while iteration 1's
rollouts are under way (the inference server has served decisions), the worker that owns
both drawn scenes is killed (SIGKILL of its program): the supervisor actor restarts it and
the learner re-dispatches its jobs; then the other worker's actor is killed (``ray.kill``):
its program dies with it and is restarted in a new actor. Every iteration is in
metrics.jsonl once with all its episodes. ``navrl status`` shows each program's node, state
and restarts; ``navrl down``
stops everything, with no program process left.

Marked slow (about 1-2 min on 2 cores); skipped when Ray (the ``[ray]`` extra) is missing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from tests.fleet import KEY, StatusWatch, scene_hash, write_pool

ray = pytest.importorskip("ray", reason='Ray is not installed (pip install -e ".[ray]")')
pytestmark = pytest.mark.slow

# B = 2: both drawn every iteration, and both owned by one worker (rendezvous hashing over
# worker0 and worker1), which runs their jobs one after the other: killed while the server
# serves decisions, it holds an unfinished job, whatever the episodes' lengths
SCENES = ["house-train-0000", "commercial-train-0000"]


@pytest.fixture
def cluster():
    """Two Ray nodes on this host: head {navrl_head: 1}, sim {navrl_sim: 1}."""
    from ray.cluster_utils import Cluster

    c = Cluster(
        initialize_head=True, head_node_args={"num_cpus": 4, "resources": {"navrl_head": 1}}
    )
    sim = c.add_node(num_cpus=4, resources={"navrl_sim": 1})
    c.wait_for_nodes()
    c.nodes_of = {"head": c.head_node.node_id[:8], "sim": sim.node_id[:8]}
    yield c
    if ray.is_initialized():
        ray.shutdown()
    c.shutdown()


def _navrl(*args: str, env: dict, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rl_service.app.cli", *args],
        env=env, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def _rows(run_id: str) -> dict[str, dict]:
    from rl_service.app.fleet.ray_launch import supervisor_name

    sup = ray.get_actor(supervisor_name(run_id), namespace="navrl")
    return {r["name"]: r for r in ray.get(sup.status.remote(), timeout=60)["programs"]}


def _wait(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while not (got := pred()):
        assert time.monotonic() < deadline, f"not within {timeout} s: {what}"
        time.sleep(0.5)
    return got


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def test_fleet_on_two_ray_nodes_trains_restarts_a_killed_worker_and_stops(
    assets,
    cluster,
    tmp_path,
):
    from learner.grpo.dispatcher import rendezvous_owner
    from rl_service.net.transport import free_port

    t0 = time.monotonic()
    write_pool(tmp_path / "pool.json", SCENES)
    run, run_id, ep = tmp_path / "run", f"raytest{os.getpid()}", f"tcp/127.0.0.1:{free_port()}"
    data = yaml.safe_load(Path("deploy/configs/fleet_tiny.yaml").read_text())
    data["sim"], data["rewards"] = {"max_steps": 20}, {"vln": {"t0": 20}}  # iterations last
    data["transport"] = {"run_id": run_id}
    head, sim = ["CPU=1", "navrl_head=0.1"], ["CPU=1", "navrl_sim=0.1"]
    data["fleet"].update(
        run_dir=str(run), router=ep, sft_checkpoint=str(assets / "sft.safetensors"),
        tokenizer=str(assets / "rvq.safetensors"), pool=str(tmp_path / "pool.json"),
        startsecs=15, ray={"router": head, "infer": head, "learner": head, "workers": sim},
    )  # fmt: skip
    cfg_file = tmp_path / "fleet.yaml"
    cfg_file.write_text(yaml.safe_dump(data))
    env = {**os.environ, "NAVRL_FLEET_KEY": KEY, "RAY_ADDRESS": cluster.address}

    up = _navrl("up", str(cfg_file), "--launcher", "ray", "--iterations", "2", env=env)
    assert up.returncode == 0, up.stdout + up.stderr
    t_up = time.monotonic() - t0
    ray.init(address=cluster.address, namespace="navrl", log_to_driver=False)
    seen_pids: set[int] = set()
    try:
        rows = _rows(run_id)
        seen_pids |= {r["pid"] for r in rows.values() if r["pid"]}
        where = {n: r["node"].split("/")[1] for n, r in rows.items()}
        assert where == {
            "router": cluster.nodes_of["head"], "infer0": cluster.nodes_of["head"],
            "learner": cluster.nodes_of["head"], "worker0": cluster.nodes_of["sim"],
            "worker1": cluster.nodes_of["sim"],
        }, rows  # fmt: skip
        # the key reached the programs through the file, never on a command line
        assert KEY not in Path(f"/proc/{rows['router']['pid']}/cmdline").read_text()

        (victim,) = {rendezvous_owner(scene_hash(x), {"worker0", "worker1"}) for x in SCENES}
        watch = StatusWatch(ep, run_id=run_id)
        try:
            watch.wait(lambda r: r.role == "infer_server" and r.metrics["decisions"] > 0, 120)
        finally:
            watch.close()
        old_pid = rows[victim]["pid"]
        os.kill(old_pid, 9)  # SIGKILL of the worker's program mid-iteration
        t_kill = time.monotonic()
        new = _wait(
            lambda: (r := _rows(run_id)[victim])["restarts"] >= 1 and r["pid"] and r,
            60, f"{victim} restarted",
        )  # fmt: skip
        t_restart = time.monotonic() - t_kill
        assert new["pid"] != old_pid and new["node"].split("/")[1] == cluster.nodes_of["sim"]
        # a crash, or a failed start when it came within fleet.startsecs of the start
        assert "exit status -9" in new["said"], new
        seen_pids.add(new["pid"])
        # the other worker's actor killed (ray.kill): its program dies with it and is restarted
        other = ({"worker0", "worker1"} - {victim}).pop()
        gone = _rows(run_id)[other]
        ray.kill(ray.get_actor(gone["actor"], namespace="navrl"))
        t_kill = time.monotonic()
        _wait(lambda: not _alive(gone["pid"]), 30, f"{other}'s program gone with its actor")
        back = _wait(
            lambda: (r := _rows(run_id)[other])["restarts"] >= 1 and r["pid"] and r,
            60, f"{other} restarted",
        )  # fmt: skip
        assert "lost (its actor died)" in back["said"] and back["actor"] != gone["actor"], back
        t_restart2 = time.monotonic() - t_kill
        seen_pids.add(back["pid"])

        _wait(lambda: _rows(run_id)["learner"]["state"] == "EXITED", 240, "learner done")
        t_trained = time.monotonic() - t0
        rows = _rows(run_id)
        assert rows["learner"]["exit_status"] == 0 and rows["learner"]["restarts"] == 0
        metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        assert [m["iteration"] for m in metrics] == [1, 2]  # each once, none lost
        assert [m["episodes"] for m in metrics] == [4, 4]  # B x G = 2 x 2 each
        assert metrics[0]["redispatches"] >= 1, metrics[0]  # the victim's jobs moved

        status = _navrl(
            "status", "--config", str(cfg_file), "--connect", ep, "--seconds", "0", env=env
        )
        assert status.returncode == 0, status.stderr
        table = status.stdout
        assert f"Ray fleet of {run.resolve()} (run {run_id}" in table
        for name in ("router", "infer0", "worker0", "worker1", "learner"):
            assert name in table
        vrow = next(x for x in table.splitlines() if x.strip().startswith(victim + " "))
        assert cluster.nodes_of["sim"] in vrow and "RUNNING" in vrow and " 1 " in vrow, vrow
        for name in (victim, other):  # the program's own log, of both starts
            assert (run / "logs" / run_id / f"{name}.log").read_text().count(": started (") == 2
    finally:
        t_down = time.monotonic()
        down = _navrl("down", str(run), env=env)
        t_down = time.monotonic() - t_down
    assert down.returncode == 0, down.stdout + down.stderr
    for name in ("router", "infer0", "worker0", "worker1"):  # SIGINT: each stops cleanly
        assert f"{name} stopped (exit status 0)" in down.stderr, down.stderr
    assert "learner exited (exit status 0; expected)" in down.stderr, down.stderr
    assert not (run / "ray_fleet.json").exists()
    with pytest.raises(ValueError):  # the supervisor actor is gone
        ray.get_actor(f"navrl-fleet-{run_id}", namespace="navrl")
    _wait(lambda: not any(_alive(p) for p in seen_pids), 30, "every program gone")
    left = [
        p.name for p in Path("/proc").iterdir()
        if p.name.isdigit() and _alive(int(p.name))
        and str(run) in (p / "cmdline").read_bytes().decode(errors="replace")
    ]  # fmt: skip
    assert not left, left
    print(table)
    print(
        f"ray fleet: 2 nodes (head: router infer0 learner; sim: worker0 worker1), "
        f"iterations {[m['iteration'] for m in metrics]}, redispatches "
        f"{[m['redispatches'] for m in metrics]}, {victim} (SIGKILL) restarted in "
        f"{t_restart:.1f} s, "
        f"{other} (ray.kill of its actor) in {t_restart2:.1f} s, "
        f"up after {t_up:.0f} s, trained after {t_trained:.0f} s, down took {t_down:.0f} s, "
        f"total {time.monotonic() - t0:.0f} s"
    )
