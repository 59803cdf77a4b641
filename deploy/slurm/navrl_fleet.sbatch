#!/bin/bash
# sbatch deploy/slurm/navrl_fleet.sbatch            (from the repository root, on a shared filesystem)
#
# One navrl fleet over the nodes of a Slurm allocation, one host role per node (the recipe of
# deploy/README.md, "Two or more machines", with Slurm doing the copying and the start order):
#   node 0      router + learner + inference server(s)        (`navrl up`, fleet.roles)
#   nodes 1..N  a router connected to node 0's + simulator workers
# (an allocation of one node: node 0 runs the simulator workers too).
# `srun` starts one task per node; each task runs `navrl up` for its node (a supervisord of
# its own, logs in its run folder), then stays until the learner is done (node 0) or node 0
# says so (the others), and runs `navrl down`. scancel or the time limit (SIGTERM) stops every
# node's fleet cleanly.
#
# Requeue (--requeue, below): a job that Slurm requeues (its node lost, `scontrol requeue`)
# starts again with the same job id, so the same run folder, fleet key and run id: node 0's
# `navrl up` finds the learner's state there and the learner resumes from its last checkpoint
# (an iteration cut off by the loss is redone, none is written twice). What a lost node's
# supervisord left in a run folder (its socket, pid file) does not block the new start; a
# supervisord of an earlier start of this job that still answers there is stopped first.
# The output file is appended to (--open-mode=append), so it holds every start.
#
# The inputs are the config's fleet.sft_checkpoint, fleet.tokenizer and fleet.pool (e.g. the
# quickstart's), on the shared filesystem, so every node reads the same files: node 0 needs
# all three, the worker nodes the tokenizer only. Settings (environment, all optional):
#   NAVRL_CONFIG      base config, every section the same on every node (default
#                     deploy/configs/multihost_a.yaml; its fleet.roles/host/router are set here)
#   NAVRL_RUN         the run folder on the shared filesystem (default runs/slurm-<job id>):
#                     node 0's run (checkpoints, metrics.jsonl, logs) is NAVRL_RUN/head
#   NAVRL_LOCAL       node-local folder for the worker nodes' run folders (supervisord's socket
#                     and logs; default ${TMPDIR:-/tmp}/navrl-<job id>)
#   NAVRL_ITERATIONS  GRPO iterations (default: the config's learner.iterations)
#   NAVRL_WORKERS     simulator workers per worker node, or on node 0 of a one-node job
#                     (default: one per 2 CPUs of the task)
#   NAVRL_PORT        the routers' port (default 7447; node 0's must be reachable from the
#                     other nodes: open it, tcp)
#   NAVRL_HEAD_ADDR   node 0's address as the other nodes reach it (default: its NodeAddr in
#                     `scontrol show node`, else its name resolved by getent, the first address)
#   NAVRL_DRY_RUN     1: each node writes its `navrl up` arguments, one a line, to
#                     NAVRL_RUN/dry-run/<host> and starts nothing (tests/test_slurm_script.py)
#   NAVRL_PYTHON      the interpreter that has navrl (default: python3 on PATH, e.g. the venv's)
# The fleet key is made once per run folder (NAVRL_RUN/fleet.key, mode 0600) and reaches every
# task through the environment ($NAVRL_FLEET_KEY); srun passes the environment on.
#
# A GPU for the learner and the inference servers: ask for it on node 0 only with a
# heterogeneous job (`#SBATCH --gres=gpu:1` in the first component, `#SBATCH hetjob`, then the
# worker nodes), or give every node one; with policy.backend hf, policy.hf.device auto puts
# both on the node's GPU. Simulator workers render on the CPU (MuJoCo EGL / Mesa).
#SBATCH --job-name=navrl-fleet
#SBATCH --nodes=3
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --time=04:00:00
#SBATCH --output=navrl-fleet-%j.out
#SBATCH --open-mode=append
#SBATCH --requeue
set -euo pipefail

PY=${NAVRL_PYTHON:-python3}
JOB=${SLURM_JOB_ID:?run this script with sbatch (SLURM_JOB_ID is not set)}
PORT=${NAVRL_PORT:-7447}
RUN=$(realpath -m "${NAVRL_RUN:-runs/slurm-$JOB}")  # absolute: the same path on every node
LOCAL=${NAVRL_LOCAL:-${TMPDIR:-/tmp}/navrl-$JOB}
CONFIG=${NAVRL_CONFIG:-deploy/configs/multihost_a.yaml}

node_main() {
    # One node's task (srun runs it once per node): its navrl up, the wait, navrl down.
    local id=${SLURM_NODEID:?} run args=() ready="$RUN/ready.$JOB" done="$RUN/done.$JOB"
    local host="n$id"  # fleet.host: program names and ids n0-learner, n1-worker0, ...
    local workers=${NAVRL_WORKERS:-$(( ${SLURM_CPUS_PER_TASK:-2} / 2 ))}
    (( workers > 0 )) || workers=1
    if [[ $id == 0 ]]; then
        run="$RUN/head"
        if (( ${SLURM_JOB_NUM_NODES:-1} > 1 )); then
            args=(--set "fleet.roles=[router,infer,learner]")
        else  # no worker nodes: node 0 rolls out too
            args=(--set "fleet.roles=[router,infer,workers,learner]"
                  --set "fleet.num_sim_workers=$workers")
        fi
        args+=(--set "fleet.router='$HEAD'"  # YAML-quoted: an IPv6 endpoint holds [ ]
               --set "transport.connect=['$HEAD']")
        [[ -n ${NAVRL_ITERATIONS:-} ]] && args+=(--iterations "$NAVRL_ITERATIONS")
    else
        run="$LOCAL/$host"
        while [[ ! -s $ready ]]; do  # node 0's run id, written once its fleet is up
            [[ -e $done ]] && return 1  # node 0 failed before it was up
            sleep 1
        done
        args=(--set "fleet.roles=[router,workers]"
              --set "fleet.router=tcp/127.0.0.1:$PORT"  # local clients only: nothing inbound
              --set "fleet.router_connect=['$HEAD']"
              --set "transport.connect=[tcp/127.0.0.1:$PORT]"
              --set "transport.run_id=$(cat "$ready")"
              --set "transport.learner_public_key='$(cat "$ready.pub" 2>/dev/null || true)'"
              --set "fleet.num_sim_workers=$workers")
    fi
    args=("$CONFIG" --set "fleet.host=$host" --set "fleet.run_dir=$run" "${args[@]}")
    if [[ ${NAVRL_DRY_RUN:-0} == 1 ]]; then
        mkdir -p "$RUN/dry-run"
        printf '%s\n' "${args[@]}" > "$RUN/dry-run/$host"
        [[ $id == 0 ]] && echo "dry-run-$JOB" > "$ready"
        return 0
    fi
    mkdir -p "$run"
    if [[ -S $run/supervisor.sock ]] && "$PY" -m supervisor.supervisorctl \
        -c "$run/supervisord.conf" pid >/dev/null 2>&1; then
        # a fleet of an earlier start of this job (before a requeue) still runs here
        echo "navrl fleet: $host: stopping the fleet an earlier start left in $run" >&2
        "$PY" -m rl_service.app.cli down "$run" || true
    fi
    if ! "$PY" -m rl_service.app.cli up "${args[@]}"; then
        [[ $id == 0 ]] && touch "$done"  # the worker nodes stop waiting
        return 1
    fi
    trap '"$PY" -m rl_service.app.cli down "$run"; exit 143' TERM INT
    if [[ $id == 0 ]]; then
        # the learner's public key first (workers check its jobs' signatures), then the run id
        cat "$run/learner.pub" > "$ready.pub"
        cat "$run/run_id" > "$ready.tmp" && mv "$ready.tmp" "$ready"
        # the learner exits after its iterations (EXITED), or keeps crashing (FATAL)
        local state=""
        until [[ $state =~ EXITED|FATAL|STOPPED ]]; do
            sleep 10 & wait $!  # `wait`: the TERM trap runs at once
            # supervisorctl's exit status is non-zero for a program that is not running
            state=$("$PY" -m supervisor.supervisorctl -c "$run/supervisord.conf" \
                    status "$host-learner" || true)
        done
        touch "$done"
    else
        while [[ ! -e $done ]]; do sleep 5 & wait $!; done
    fi
    "$PY" -m rl_service.app.cli down "$run"
}

if [[ ${1:-} == node ]]; then  # a task of the srun below
    node_main
    exit
fi

# --- the batch step: key, node 0's address, one task per node --------------------------------
mkdir -p "$RUN"
if [[ ! -s $RUN/fleet.key ]]; then
    (umask 077 && "$PY" -c 'import secrets; print(secrets.token_hex(32))' > "$RUN/fleet.key")
fi
export NAVRL_FLEET_KEY=$(cat "$RUN/fleet.key")
mapfile -t node_names < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
head_node=${node_names[0]:?no nodes in SLURM_JOB_NODELIST}
if [[ -z ${NAVRL_HEAD_ADDR:-} ]]; then  # the address Slurm itself reaches node 0 at
    NAVRL_HEAD_ADDR=$(scontrol show node "$head_node" 2>/dev/null |
                      sed -n 's/.*NodeAddr=\([^ ]*\).*/\1/p' | head -n 1) || true
    [[ $NAVRL_HEAD_ADDR == "$head_node" ]] && NAVRL_HEAD_ADDR=""  # a name: resolve it below
fi
if [[ -z ${NAVRL_HEAD_ADDR:-} ]]; then
    NAVRL_HEAD_ADDR=$(getent hosts "$head_node" | awk 'NR == 1 {print $1}') || true
fi
HEAD_ADDR=${NAVRL_HEAD_ADDR:?cannot resolve node 0 ($head_node): set NAVRL_HEAD_ADDR}
[[ $HEAD_ADDR == *:* && $HEAD_ADDR != \[* ]] && HEAD_ADDR="[$HEAD_ADDR]"  # IPv6 in an endpoint
HEAD="tcp/$HEAD_ADDR:$PORT"  # node 0's router, as every node reaches it
export HEAD HEAD_ADDR PORT RUN LOCAL CONFIG PY
rm -f "$RUN/ready.$JOB" "$RUN/ready.$JOB.pub" "$RUN/done.$JOB"
# sbatch runs a copy of this script that only the batch node has: the tasks run one on the
# shared filesystem
cp "$0" "$RUN/navrl_fleet.sbatch"
echo "navrl fleet: node 0 = $head_node ($HEAD), ${SLURM_JOB_NUM_NODES:-?} nodes, run $RUN" \
     "(start $(( ${SLURM_RESTART_COUNT:-0} + 1 )) of job $JOB)"
srun --ntasks-per-node=1 --kill-on-bad-exit=0 bash "$RUN/navrl_fleet.sbatch" node &
srun_pid=$!
# scancel / the time limit: srun passes SIGTERM on to the tasks; this step waits for their
# `navrl down` (within Slurm's KillWait) instead of ending first
trap 'wait "$srun_pid"' TERM INT
rc=0
wait "$srun_pid" || rc=$?
exit "$rc"
