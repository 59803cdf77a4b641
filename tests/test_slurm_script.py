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

from rl_service.app.fleet.programs import fleet_programs
from rl_service.config import config_to_dict
from tests.slurm_dry_run import SCRIPT, dry_run, up_config


def test_the_batch_script_parses():
    assert shutil.which("bash")
    done = subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_the_batch_script_renders_one_fleet_over_the_nodes(tmp_path):
    nodes = dry_run(tmp_path, 3)
    assert sorted(nodes) == ["n0", "n1", "n2"]
    cfgs = {host: up_config(argv) for host, argv in nodes.items()}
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
    nodes = dry_run(tmp_path, 2, head_addr="")  # getent's answer for node0: fd00::7
    cfg, _ = up_config(nodes["n1"])
    assert cfg.fleet.router_connect == ("tcp/[fd00::7]:7447",)
    head, _ = up_config(nodes["n0"])
    assert head.fleet.router == "tcp/[fd00::7]:7447"


def test_the_batch_script_outside_slurm_says_so():
    env = {k: v for k, v in os.environ.items() if k != "SLURM_JOB_ID"}
    done = subprocess.run(["bash", str(SCRIPT)], env=env, capture_output=True, text=True)
    assert done.returncode != 0 and "run this script with sbatch" in done.stderr
