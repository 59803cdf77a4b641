"""deploy/slurm/navrl_fleet.sbatch: it parses, and renders one consistent fleet over the nodes.

The script runs under a stand-in ``srun`` (one task per node, SLURM_NODEID set, all at once)
and ``scontrol``, in its dry-run mode, where each node writes the ``navrl up`` arguments it
would run. Those must load as configs that make one fleet: node 0 runs the router, the
learner and the inference server on the address the others connect to; every other node a
router connected to node 0's and workers, with node 0's run id; the program ids are unique
across nodes; every section but fleet and transport is the same on every node.
"""

import os
import shutil
import subprocess
from pathlib import Path

from rl_service.app.fleet.programs import fleet_programs
from rl_service.config import config_to_dict, load_config

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "deploy" / "slurm" / "navrl_fleet.sbatch"

FAKE_SRUN = """#!/bin/bash
# srun of one task per node: every task at once, SLURM_NODEID 0..N-1
while [[ $1 == --* ]]; do shift; done
pids=()
for ((i = 0; i < SLURM_JOB_NUM_NODES; i++)); do
    SLURM_NODEID=$i SLURMD_NODENAME=node$i "$@" &
    pids+=($!)
done
rc=0
for p in "${pids[@]}"; do wait "$p" || rc=$?; done
exit $rc
"""
FAKE_GETENT = """#!/bin/bash
# getent hosts NAME: an IPv6 address for node0
[[ $2 == node0 ]] && echo "fd00::7 node0"
"""
FAKE_SCONTROL = """#!/bin/bash
# scontrol show hostnames LIST: the allocation's node names, one a line
for ((i = 0; i < SLURM_JOB_NUM_NODES; i++)); do echo "node$i"; done
"""


def test_the_batch_script_parses():
    assert shutil.which("bash")
    done = subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def _dry_run(tmp_path: Path, nodes: int, head_addr: str = "10.1.2.3") -> dict[str, list[str]]:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, text in (("srun", FAKE_SRUN), ("scontrol", FAKE_SCONTROL), ("getent", FAKE_GETENT)):
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    run = tmp_path / "run"
    env = {
        **os.environ,
        "PATH": f"{bin_dir}:{os.environ['PATH']}",
        "SLURM_JOB_ID": "4242",
        "SLURM_JOB_NODELIST": f"node[0-{nodes - 1}]",
        "SLURM_JOB_NUM_NODES": str(nodes),
        "SLURM_CPUS_PER_TASK": "8",
        "NAVRL_HEAD_ADDR": head_addr,
        "NAVRL_RUN": str(run),
        "NAVRL_LOCAL": str(tmp_path / "local"),
        "NAVRL_ITERATIONS": "7",
        "NAVRL_DRY_RUN": "1",
    }
    env.pop("NAVRL_FLEET_KEY", None)
    done = subprocess.run(
        ["bash", str(SCRIPT)], env=env, cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stdout + done.stderr
    head = f"tcp/{head_addr or '[fd00::7]'}:7447"
    assert f"node 0 = node0 ({head}), {nodes} nodes" in done.stdout, done.stdout
    key = run / "fleet.key"
    assert key.stat().st_mode & 0o777 == 0o600 and len(key.read_text().strip()) == 64
    return {p.name: p.read_text().splitlines() for p in sorted((run / "dry-run").iterdir())}


def _config(argv: list[str]):
    """The config that ``navrl up ARGV`` would load, and its --iterations."""
    config, rest = argv[0], argv[1:]
    sets, iterations = [], None
    while rest:
        flag, value, *rest = rest
        if flag == "--set":
            sets.append(value)
        else:
            assert flag == "--iterations", flag
            iterations = int(value)
    return load_config(ROOT / config, sets), iterations


def test_the_batch_script_renders_one_fleet_over_the_nodes(tmp_path):
    nodes = _dry_run(tmp_path, 3)
    assert sorted(nodes) == ["n0", "n1", "n2"]
    cfgs = {host: _config(argv) for host, argv in nodes.items()}
    head, iterations = cfgs["n0"]
    head_router = "tcp/10.1.2.3:7447"
    assert iterations == 7
    assert head.fleet.roles == ("router", "infer", "learner") and head.fleet.host == "n0"
    assert head.fleet.router == head_router and head.transport.connect == (head_router,)
    assert head.fleet.run_dir == str(tmp_path / "run" / "head")
    ids = []
    for host, (cfg, its) in cfgs.items():
        ids += [p.name for p in fleet_programs(cfg, "c.yaml")]
        same = {k: v for k, v in config_to_dict(cfg).items() if k not in ("fleet", "transport")}
        assert same == {
            k: v for k, v in config_to_dict(head).items() if k not in ("fleet", "transport")
        }, host
        if host == "n0":
            continue
        f = cfg.fleet
        assert its is None and f.roles == ("router", "workers") and f.host == host
        assert f.router_connect == (head_router,)
        assert f.router == "tcp/127.0.0.1:7447" and cfg.transport.connect == (f.router,)
        assert cfg.transport.run_id == "dry-run-4242"  # node 0's, as the workers need
        assert f.num_sim_workers == 4  # one per 2 CPUs of the task
        assert f.run_dir == str(tmp_path / "local" / host)
        assert f.tokenizer == head.fleet.tokenizer  # one file on the shared filesystem
    assert len(ids) == len(set(ids)), ids  # program names (and process ids) unique
    assert {"n0-learner", "n0-infer0", "n1-worker0", "n2-worker3"} <= set(ids)


def test_the_batch_script_resolves_node_0_and_brackets_an_ipv6_address(tmp_path):
    nodes = _dry_run(tmp_path, 2, head_addr="")  # getent's answer for node0: fd00::7
    cfg, _ = _config(nodes["n1"])
    assert cfg.fleet.router_connect == ("tcp/[fd00::7]:7447",)
    head, _ = _config(nodes["n0"])
    assert head.fleet.router == "tcp/[fd00::7]:7447"


def test_the_batch_script_outside_slurm_says_so():
    env = {k: v for k, v in os.environ.items() if k != "SLURM_JOB_ID"}
    done = subprocess.run(["bash", str(SCRIPT)], env=env, capture_output=True, text=True)
    assert done.returncode != 0 and "run this script with sbatch" in done.stderr
