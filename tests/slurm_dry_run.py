"""The Slurm batch script's dry run under stand-in ``srun``, ``scontrol`` and ``getent``.

:func:`dry_run` runs ``deploy/slurm/navrl_fleet.sbatch`` in its dry-run mode over N stand-in
nodes and returns the ``navrl up`` arguments each node would run; :func:`up_config` loads
those as the config ``navrl up`` would. Shared by tests/test_slurm_script.py and
tests/test_slurm_cluster.py.
"""

import os
import subprocess
from pathlib import Path

from rl_service.config import load_config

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


def dry_run(tmp_path: Path, nodes: int, head_addr: str = "10.1.2.3") -> dict[str, list[str]]:
    """Run the batch script's dry run on ``nodes`` stand-in nodes; each node's ``navrl up`` argv.

    Also checks what the script says of node 0 and that it wrote the fleet key 0600.
    """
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


def up_config(argv: list[str]):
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
