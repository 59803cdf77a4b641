#!/bin/bash
# deploy/slurm/local_cluster.sh up DIR [NODES]     a Slurm cluster on this machine, in DIR
#
# A throw-away Slurm cluster (Debian's slurm-wlm: `./setup.sh slurm`; root) to try
# navrl_fleet.sbatch on one machine before a real cluster, and what
# tests/test_slurm_cluster.py runs. Everything lives in DIR (keep it short: munge's and
# supervisord's unix socket paths are limited to 107 bytes): its own munge key and munged
# (its own socket, not the system's), slurm.conf, slurmctld's state, each slurmd's spool,
# pid files and logs. No accounting, no cgroups (proctrack/linuxproc, task/none), JobRequeue=1
# and ReturnToService=2 (a node whose slurmd comes back is used again at once).
#
#   up DIR [NODES]       NODES=1 (default): one node, "localhost", slurmctld and slurmd on this
#                        host's network. NODES=2: two nodes n0 and n1, each slurmd in a network
#                        namespace of its own (n0 10.77.1.1, n1 10.77.1.2, one veth link between
#                        them; slurmctld runs in n0's), as two hosts that share the filesystem.
#                        Returns once every node is idle (or fails, with the daemons' logs).
#   down DIR             stop every daemon of DIR (and what its jobs left), delete the namespaces
#   exec DIR CMD...      CMD as a client of the cluster (SLURM_CONF set; in n0's namespace for
#                        NODES=2): `exec DIR sbatch ...`, `exec DIR squeue`, `exec DIR scancel 7`
#   kill-node DIR NODE   a node loss: SIGKILL the node's slurmd, its slurmstepds and every process
#                        of a job step on it (whatever has SLURMD_NODENAME=NODE of this cluster,
#                        supervisord and its programs included), all at once
#   start-node DIR NODE  start the node's slurmd again, its spool emptied (the node is back;
#                        ReturnToService=2)
#
# Ports: slurmctld SLURM_LOCAL_PORT (default 6817), each slurmd the next one. With NODES=1 they
# are this host's ports: pick free ones where 6817/6818 are taken.
#
# Try the fleet on it (the tiny inputs of the quickstart, see deploy/README.md, "Slurm"):
#   deploy/slurm/local_cluster.sh up /tmp/sl
#   NAVRL_PYTHON=$PWD/.venv/bin/python NAVRL_CONFIG=deploy/configs/multihost_a.yaml \
#     deploy/slurm/local_cluster.sh exec /tmp/sl sbatch --nodes=1 --cpus-per-task=2 \
#     deploy/slurm/navrl_fleet.sbatch
#   deploy/slurm/local_cluster.sh down /tmp/sl
set -euo pipefail
PATH=$PATH:/usr/sbin:/sbin

die() {
    echo "local_cluster.sh: $*" >&2
    exit 1
}

[[ $# -ge 2 ]] || die "usage: $0 up DIR [NODES] | down DIR | exec DIR CMD... | kill-node DIR NODE | start-node DIR NODE"
cmd=$1
DIR=$(realpath -m "$2")
shift 2
ENVF=$DIR/cluster.env  # what `up` chose: NODES, the namespaces, the ports

load() {
    [[ -s $ENVF ]] || die "no cluster in $DIR (run: $0 up $DIR)"
    # shellcheck disable=SC1090
    . "$ENVF"
}

# the command prefix that runs in node NAME's network (nothing for NODES=1). nsenter, not
# `ip netns exec`: that one mounts a sysfs of its own, without /sys/fs/cgroup, and slurmd
# (its cgroup plugin loads whatever the proctrack) does not start without it
in_node() {
    if [[ $NODES == 1 ]]; then return; fi
    local i=${1#n}
    printf 'nsenter --net=/run/netns/%s ' "${NETNS[$i]}"
}

node_names() {
    if [[ $NODES == 1 ]]; then echo localhost; else echo n0 n1; fi
}

pid_alive() { [[ -s $1 ]] && kill -0 "$(cat "$1")" 2>/dev/null; }

start_slurmd() {
    local name=$1
    # NAVRL_LOCAL_SLURM marks the slurmd and the slurmstepds it starts (they inherit it)
    # shellcheck disable=SC2046
    env NAVRL_LOCAL_SLURM="$DIR:$name" SLURM_CONF="$DIR/slurm.conf" \
        $(in_node "$name") slurmd -f "$DIR/slurm.conf" -N "$name" ||
        die "slurmd $name did not start: $(tail -5 "$DIR/log/slurmd-$name.log" 2>/dev/null)"
}

# pids of this cluster's processes: its daemons (marked NAVRL_LOCAL_SLURM=DIR[:NODE]), its
# slurmstepds (SLURM_CONF=DIR/slurm.conf; slurmd passes no other mark on), its jobs' processes
# (that SLURM_CONF and a SLURM_JOB_ID: supervisord and its programs too, which leave Slurm's
# process tracking). With NODE: that node's slurmd, and the slurmstepds and job processes of
# the node (SLURMD_NODENAME=NODE; with NODES=2, whatever runs in its network namespace).
cluster_pids() {
    local node=${1:-} ns=""
    [[ -n $node && $NODES == 2 ]] && ns=/run/netns/${NETNS[${node#n}]}
    python3 - "$DIR" "$node" "$ns" <<'PY'
import os, sys

cluster, node, ns = sys.argv[1:4]
ns_ino = os.stat(ns).st_ino if ns else None
for pid in filter(str.isdigit, os.listdir("/proc")):
    if int(pid) == os.getpid():
        continue
    try:
        with open(f"/proc/{pid}/environ", "rb") as f:
            env = dict(x.split(b"=", 1) for x in f.read().split(b"\0") if b"=" in x)
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmd = f.read().decode(errors="replace")
        in_ns = ns_ino is None or os.stat(f"/proc/{pid}/ns/net").st_ino == ns_ino
    except OSError:
        continue
    get = lambda k: env.get(k.encode(), b"").decode(errors="replace")  # noqa: E731
    mark, conf = get("NAVRL_LOCAL_SLURM"), get("SLURM_CONF") == f"{cluster}/slurm.conf"
    daemon = mark == f"{cluster}:{node}" or (not node and mark.split(":")[0] == cluster)
    stepd = conf and cmd.startswith("slurmstepd:") and in_ns
    job = conf and get("SLURM_JOB_ID") and (not node or get("SLURMD_NODENAME") == node)
    if daemon or stepd or (job and in_ns):
        print(pid)
PY
}

wait_idle() {
    local deadline=$((SECONDS + ${1:-60})) out=""
    while ((SECONDS < deadline)); do
        # shellcheck disable=SC2046
        out=$(SLURM_CONF=$DIR/slurm.conf $(in_node n0) sinfo -h -N -o '%N %t' 2>&1) || true
        if [[ -n $out ]] && ! grep -qv ' idle$' <<<"$out"; then
            return 0
        fi
        sleep 0.5
    done
    echo "nodes not idle after ${1:-60} s: $out" >&2
    tail -n 5 "$DIR"/log/*.log >&2 || true
    return 1
}

up() {
    local nodes=${1:-1} port=${SLURM_LOCAL_PORT:-6817} ctl_addr names
    [[ $nodes == 1 || $nodes == 2 ]] || die "NODES: expected 1 or 2, got $nodes"
    [[ $(id -u) == 0 ]] || die "needs root (slurmd, munged and network namespaces)"
    for b in munged slurmctld slurmd sbatch; do
        command -v $b >/dev/null || die "no $b: install slurm-wlm and munge (./setup.sh slurm)"
    done
    [[ ! -s $ENVF ]] || die "$DIR already holds a cluster (run: $0 down $DIR)"
    mkdir -p "$DIR"/{munge,state,spool,log,run}
    chmod 700 "$DIR/munge"
    NODES=$nodes
    NETNS=()
    if [[ $nodes == 2 ]]; then
        local tag
        tag=nvs$(md5sum <<<"$DIR" | cut -c1-6)
        NETNS=("${tag}0" "${tag}1")
        ip netns add "${NETNS[0]}"
        ip netns add "${NETNS[1]}"
        ip link add "${tag}v0" netns "${NETNS[0]}" type veth peer name "${tag}v1" netns "${NETNS[1]}"
        for i in 0 1; do
            ip -n "${NETNS[$i]}" link set lo up
            ip -n "${NETNS[$i]}" addr add "10.77.1.$((i + 1))/24" dev "${tag}v$i"
            ip -n "${NETNS[$i]}" link set "${tag}v$i" up
        done
        ctl_addr=10.77.1.1
    else
        ctl_addr=127.0.0.1
    fi
    printf 'NODES=%s\nNETNS=(%s)\nPORT=%s\n' "$nodes" "${NETNS[*]}" "$port" >"$ENVF"

    dd if=/dev/urandom of="$DIR/munge/munge.key" bs=1024 count=1 status=none
    chmod 400 "$DIR/munge/munge.key"
    # -f: munged refuses a socket folder of root's other than /run/munge without it
    NAVRL_LOCAL_SLURM=$DIR munged -f --socket="$DIR/munge/munge.sock" \
        --key-file="$DIR/munge/munge.key" --pid-file="$DIR/munge/munged.pid" \
        --log-file="$DIR/log/munged.log" --seed-file="$DIR/munge/munged.seed" 2>>"$DIR/log/munged.log" ||
        die "munged did not start: $(tail -3 "$DIR/log/munged.log")"

    # the node's layout exactly as slurmd finds it (slurmd -C): slurmctld 22.05 crashed
    # (segfault) allocating a requeued job on a node that re-registered with a layout other
    # than its configured one (CPUs=2 alone means 2 sockets of 1 core)
    local nodelines="" hw
    hw=$(slurmd -C | head -n 1 | tr ' ' '\n' |
         grep -E '^(CPUs|Boards|SocketsPerBoard|CoresPerSocket|ThreadsPerCore)=' | xargs)
    [[ -n $hw ]] || hw="CPUs=$(nproc)"
    if [[ $nodes == 1 ]]; then
        nodelines="NodeName=localhost NodeAddr=127.0.0.1 $hw Port=$((port + 1)) State=UNKNOWN"
    else
        nodelines="NodeName=n0 NodeAddr=10.77.1.1 $hw Port=$((port + 1)) State=UNKNOWN
NodeName=n1 NodeAddr=10.77.1.2 $hw Port=$((port + 1)) State=UNKNOWN"
    fi
    cat >"$DIR/slurm.conf" <<EOF
# written by deploy/slurm/local_cluster.sh up $DIR $nodes
ClusterName=navrl-local
SlurmctldHost=$(hostname -s)($ctl_addr)
SlurmctldPort=$port
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$DIR/munge/munge.sock
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool/%n
SlurmctldPidFile=$DIR/run/slurmctld.pid
SlurmdPidFile=$DIR/run/slurmd-%n.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd-%n.log
SlurmctldDebug=info
SlurmdDebug=info
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/builtin
MpiDefault=none
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
JobRequeue=1
ReturnToService=2
# s: a node whose slurmd stops answering is DOWN after this (its jobs requeued)
SlurmdTimeout=10
InactiveLimit=0
KillWait=30
MinJobAge=600
$nodelines
PartitionName=local Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
    # shellcheck disable=SC2046
    env NAVRL_LOCAL_SLURM="$DIR" SLURM_CONF="$DIR/slurm.conf" $(in_node n0) \
        slurmctld -f "$DIR/slurm.conf" ||
        die "slurmctld did not start: $(tail -5 "$DIR/log/slurmctld.log" 2>/dev/null)"
    for name in $(node_names); do start_slurmd "$name"; done
    wait_idle 60 || die "the cluster in $DIR did not come up (logs in $DIR/log)"
    echo "local Slurm cluster up in $DIR: $(node_names) (run: $0 exec $DIR sbatch ...)"
}

down() {
    load
    local pids
    pids=$(cluster_pids)
    if [[ -n $pids ]]; then
        # shellcheck disable=SC2086
        kill -TERM $pids 2>/dev/null || true
        for _ in $(seq 50); do
            pids=$(cluster_pids)
            [[ -z $pids ]] && break
            sleep 0.2
        done
        # shellcheck disable=SC2086
        [[ -z $pids ]] || kill -KILL $pids 2>/dev/null || true
    fi
    for ns in "${NETNS[@]}"; do
        ip netns del "$ns" 2>/dev/null || true
    done
    rm -f "$ENVF"
    echo "local Slurm cluster in $DIR down"
}

case $cmd in
    up) up "$@" ;;
    down) down ;;
    exec)
        load
        # shellcheck disable=SC2046
        exec env SLURM_CONF="$DIR/slurm.conf" $(in_node n0) "$@"
        ;;
    kill-node)
        load
        node=${1:?kill-node DIR NODE}
        killed=""
        for _ in $(seq 100); do  # again until none is left (a dying process still shows)
            pids=$(cluster_pids "$node")
            [[ -n $pids ]] || break
            # shellcheck disable=SC2086
            kill -KILL $pids 2>/dev/null || true
            killed="$killed $pids"
            sleep 0.1
        done
        [[ -z $pids ]] || die "processes of node $node still there: $pids"
        echo "killed node $node:$(tr '\n' ' ' <<<"$killed" | xargs -n1 | sort -un | xargs)"
        ;;
    start-node)
        load
        node=${1:?start-node DIR NODE}
        # a node back from a loss starts with an empty spool (as a re-imaged one): the job
        # folders the lost slurmd left race with the requeued job's launch (slurmd 22.05
        # purged the new batch script as a stray one of the same job id, and the job FAILED)
        rm -rf "$DIR/spool/$node"/job[0-9]*
        start_slurmd "$node"
        ;;
    *) die "unknown command $cmd (up, down, exec, kill-node, start-node)" ;;
esac
