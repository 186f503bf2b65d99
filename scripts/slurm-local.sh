#!/usr/bin/env bash
# A single-node SLURM on this machine, without systemd, for trying `sweep --executor slurm` and for the tests.
#
#   scripts/slurm-local.sh start    install slurm-wlm and munge (Debian, when missing), start munged, slurmctld and
#                                   slurmd, wait until the node is idle
#   scripts/slurm-local.sh stop     stop exactly the daemons `start` started
#   scripts/slurm-local.sh status   exit 0 when this cluster answers, 1 otherwise
#   scripts/slurm-local.sh env      the line to eval so sinfo/sbatch find it: export SLURM_CONF=...
#
# Everything it writes lives in $MAMBA_POLICY_SLURM_DIR (default /tmp/mamba-policy-slurm): slurm.conf, state, spool,
# logs and the pids of the daemons it started; where /etc/slurm/slurm.conf is absent it links it there too. The node and the controller are `hostname -s`; the node gets this
# machine's CPUs and at most the memory `slurmd -C` reports; one partition `debug` (the default). Needs root.
# Exit codes: 0 done, 1 not running (status), 2 usage, 3 cannot run here (not root, no apt, a daemon failed).
set -uo pipefail

DIR=${MAMBA_POLICY_SLURM_DIR:-/tmp/mamba-policy-slurm}
CONF=$DIR/slurm.conf
PIDS=$DIR/pids
PARTITION=${MAMBA_POLICY_SLURM_PARTITION:-debug}
HOST=$(hostname -s)
export SLURM_CONF=$CONF

say() { echo "slurm-local: $*" >&2; }
cannot() { say "cannot start a local SLURM: $*"; exit 3; }

alive() {  # pid name: the process is alive and is that program
    [ -n "$1" ] && kill -0 "$1" 2>/dev/null && [ "$(cat /proc/"$1"/comm 2>/dev/null)" = "$2" ]
}

recorded() {  # name: the pid recorded for it
    [ -f "$PIDS" ] && awk -v n="$1" '$1 == n {print $2}' "$PIDS" | tail -1
}

answers() { timeout 10 sinfo -h -o %P >/dev/null 2>&1; }

node_state() { timeout 10 sinfo -h -n "$HOST" -o %t 2>/dev/null | head -1; }

install_missing() {
    local missing=""
    for p in slurmctld:slurm-wlm slurmd:slurm-wlm munged:munge sinfo:slurm-client; do
        [ -x "/usr/sbin/${p%%:*}" ] || command -v "${p%%:*}" >/dev/null 2>&1 || missing="$missing ${p#*:}"
    done
    [ -z "$missing" ] && return 0
    command -v apt-get >/dev/null 2>&1 || cannot "slurm-wlm and munge are not installed and there is no apt-get"
    say "installing slurm-wlm munge (apt-get)"
    export DEBIAN_FRONTEND=noninteractive
    if ! apt-get install -y -qq slurm-wlm munge >"$DIR/apt.log" 2>&1; then
        apt-get update -qq >>"$DIR/apt.log" 2>&1
        apt-get install -y -qq slurm-wlm munge >>"$DIR/apt.log" 2>&1 || cannot "apt-get install failed; see $DIR/apt.log"
    fi
}

write_conf() {
    local cpus mem
    cpus=$(nproc)
    mem=$(slurmd -C 2>/dev/null | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' | head -1)
    mem=${mem:-1024}
    mkdir -p "$DIR/state" "$DIR/spool" "$DIR/log"
    cat >"$CONF" <<EOF
# written by scripts/slurm-local.sh: one node, no accounting, no cgroups (runs without systemd)
ClusterName=mamba-policy
SlurmctldHost=$HOST
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
DefMemPerCPU=$((mem / cpus))
ReturnToService=2
MinJobAge=600
SlurmdTimeout=60
NodeName=$HOST CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=$PARTITION Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
}

start_munge() {
    # a munged already answering (the system's, or ours from before) is used as it is
    if munge -n </dev/null 2>/dev/null | unmunge >/dev/null 2>&1; then return 0; fi
    [ -f /etc/munge/munge.key ] || { mungekey --create >/dev/null 2>&1 || cannot "no /etc/munge/munge.key"; }
    chown munge:munge /etc/munge/munge.key 2>/dev/null; chmod 400 /etc/munge/munge.key
    mkdir -p /run/munge /var/log/munge /var/lib/munge
    chown munge:munge /run/munge /var/log/munge /var/lib/munge
    runuser -u munge -- /usr/sbin/munged || cannot "munged did not start (see /var/log/munge/munged.log)"
    local i pid
    for i in $(seq 50); do
        pid=$(cat /run/munge/munged.pid 2>/dev/null)
        alive "$pid" munged && { echo "munged $pid" >>"$PIDS"; return 0; }
        sleep 0.1
    done
    cannot "munged did not write its pid file"
}

start_daemon() {  # name
    local name=$1 i pid
    "/usr/sbin/$name" -f "$CONF" || cannot "$name did not start; see $DIR/log/$name.log"
    for i in $(seq 50); do
        pid=$(cat "$DIR/$name.pid" 2>/dev/null)
        alive "$pid" "$name" && { echo "$name $pid" >>"$PIDS"; return 0; }
        sleep 0.1
    done
    cannot "$name exited; see $DIR/log/$name.log"
}

start() {
    if alive "$(recorded slurmctld)" slurmctld && alive "$(recorded slurmd)" slurmd && answers; then
        say "already running (partition $PARTITION on $HOST); $DIR"
        return 0
    fi
    [ "$(id -u)" = 0 ] || cannot "it needs root (it installs packages and starts the daemons as root)"
    mkdir -p "$DIR" || cannot "cannot write $DIR"
    install_missing
    stop quiet  # leftovers of an earlier start that died half way
    write_conf
    # the clients' default path, so sinfo/sbatch find this cluster without SLURM_CONF (undone by stop)
    if [ ! -e /etc/slurm/slurm.conf ] && [ ! -L /etc/slurm/slurm.conf ]; then
        mkdir -p /etc/slurm && ln -s "$CONF" /etc/slurm/slurm.conf && echo "link /etc/slurm/slurm.conf" >>"$PIDS"
    fi
    start_munge
    start_daemon slurmctld
    start_daemon slurmd
    local i state
    for i in $(seq 120); do
        state=$(node_state)
        case $state in
            idle|mix|alloc) say "node $HOST $state, partition $PARTITION; export SLURM_CONF=$CONF"; return 0 ;;
        esac
        sleep 0.5
    done
    say "the node did not become idle (state '${state:-none}'); logs in $DIR/log"
    stop quiet
    exit 3
}

stop() {
    local quiet=${1:-}
    [ -f "$PIDS" ] || { [ -n "$quiet" ] || say "nothing started by this script is running"; return 0; }
    if alive "$(recorded slurmctld)" slurmctld; then  # no job of this cluster outlives it
        timeout 10 scancel --quiet --user="$(id -un)" >/dev/null 2>&1 || true
    fi
    local name pid i
    for name in slurmd slurmctld munged; do
        pid=$(recorded "$name")
        alive "$pid" "$name" || continue
        kill -TERM "$pid"
        for i in $(seq 100); do alive "$pid" "$name" || break; sleep 0.1; done
        alive "$pid" "$name" && kill -KILL "$pid"
        [ -n "$quiet" ] || say "stopped $name ($pid)"
    done
    if [ "$(recorded link)" = /etc/slurm/slurm.conf ] && [ "$(readlink /etc/slurm/slurm.conf)" = "$CONF" ]; then
        rm -f /etc/slurm/slurm.conf
    fi
    rm -f "$PIDS"
}

case ${1:-} in
    start) start ;;
    stop) stop ;;
    status)
        if answers; then sinfo; exit 0; fi
        say "not running (SLURM_CONF=$CONF)"; exit 1 ;;
    env) echo "export SLURM_CONF=$CONF" ;;
    *) echo "usage: $0 start|stop|status|env" >&2; exit 2 ;;
esac
