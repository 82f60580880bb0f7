#!/usr/bin/env bash
# A throw-away single-node Slurm cluster on localhost, for testing the workflow's batch path.
#   local-cluster.sh start STATE_DIR   configure munge + slurmctld + slurmd under STATE_DIR, start them
#   local-cluster.sh stop STATE_DIR    stop every daemon started there, by its pid
#   local-cluster.sh env STATE_DIR     print the environment clients need (eval it)
#   local-cluster.sh abandoned CONF    exit 0 if start would take over a system config linked to CONF
# Needs Debian's slurmctld, slurmd, slurm-client and munge (installed by scripts/install-slurm.sh),
# and root (slurmd runs jobs as their user). No systemd or cgroups: proctrack/linuxproc, task/none.
set -euo pipefail
action="${1:?usage: local-cluster.sh start|stop|env STATE_DIR | abandoned CONF}"
state="$(realpath -m "${2:?state dir required}")"
SYSTEM_CONF=/etc/slurm/slurm.conf

env_lines() {
    echo "export SLURM_CONF=$state/slurm.conf"
}

PIDFILES=(slurmd.pid slurmctld.pid munge/munged.pid)

# "pid start-time" of a running process (start time in clock ticks since boot, field 22 of
# /proc/PID/stat), which a reused pid does not repeat; nothing if it is not running.
process_id() {
    [ -r "/proc/$1/stat" ] && echo "$1 $(sed 's/^.*) //' "/proc/$1/stat" | cut -d' ' -f20)"
}

# The pid in PIDFILE if a daemon of ours runs under it (by name too: after a reboot the pid may
# belong to something else).
daemon_pid() {
    local pid
    [ -f "$1" ] || return 1
    pid="$(cat "$1")"
    case "$(cat "/proc/$pid/comm" 2>/dev/null)" in slurmctld | slurmd | munged) echo "$pid" ;; *) return 1 ;; esac
}

daemons_alive() {
    local f
    for f in "${PIDFILES[@]}"; do daemon_pid "$1/$f" > /dev/null && return 0; done
    return 1
}

# True when LINKED (where the system config links to) is what a run killed before its stop
# leaves behind: a deleted folder, or another local cluster's config whose daemons are gone or
# whose starter (the process that ran start, recorded in its folder's owner file) is.
abandoned_link() {
    local linked="$1" dir
    [ -n "$linked" ] || return 1
    [ -e "$linked" ] || return 0
    grep -q '^ClusterName=scanfit-local$' "$linked" || return 1
    dir="$(dirname "$linked")"
    daemons_alive "$dir" || return 0
    [ -f "$dir/owner" ] && [ "$(process_id "$(cut -d' ' -f1 "$dir/owner")")" != "$(cat "$dir/owner")" ]
}

# Stop every daemon started in DIR and unlink the system config if it is DIR's.
stop_cluster() {
    local f pid
    for f in "${PIDFILES[@]}"; do
        if pid="$(daemon_pid "$1/$f")"; then
            kill "$pid" 2>/dev/null || true
            for _ in $(seq 20); do kill -0 "$pid" 2>/dev/null || break; sleep 0.25; done
            kill -9 "$pid" 2>/dev/null || true
        fi
        rm -f "$1/$f"
    done
    if [ "$(readlink "$SYSTEM_CONF" 2>/dev/null)" = "$1/slurm.conf" ]; then rm -f "$SYSTEM_CONF"; fi
}

case "$action" in
start)
    # Checked before any daemon starts, so that a refusal leaves nothing running.
    if [ -e "$SYSTEM_CONF" ] || [ -L "$SYSTEM_CONF" ]; then
        linked="$(readlink "$SYSTEM_CONF" || true)"
        if [ "$linked" != "$state/slurm.conf" ]; then
            if ! abandoned_link "$linked"; then
                echo "local-cluster: $SYSTEM_CONF exists and is not ours; refusing to replace it" >&2
                exit 1
            fi
            echo "local-cluster: replacing $SYSTEM_CONF, left by an abandoned cluster ($linked)" >&2
            stop_cluster "$(dirname "$linked")"
        fi
    fi
    mkdir -p "$state"/{ctld,spool,munge}
    # Whoever ran start (a test session, a shell) owns the cluster: once it is gone, a later
    # start may stop the cluster and take the system config over.
    process_id "$PPID" > "$state/owner"
    chmod 700 "$state/munge"
    [ -f "$state/munge/munge.key" ] || { dd if=/dev/urandom of="$state/munge/munge.key" bs=1024 count=1 status=none; chmod 400 "$state/munge/munge.key"; }
    munged --force --key-file="$state/munge/munge.key" --socket="$state/munge/munge.socket" \
        --pid-file="$state/munge/munged.pid" --log-file="$state/munge/munged.log" --seed-file="$state/munge/munged.seed"
    # nproc alone honours OMP_NUM_THREADS (1 in the jobs and tests), not the cores there are.
    cpus=$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc)
    mem=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 * 9 / 10 ))
    cat > "$state/slurm.conf" <<CONF
ClusterName=scanfit-local
SlurmctldHost=localhost
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$state/munge/munge.socket
CredType=cred/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
MpiDefault=none
# At a time limit Slurm sends SIGTERM and, KillWait seconds later, SIGKILL: fit and ppca need
# those seconds to finish their current step and write a checkpoint.
KillWait=30
OverTimeLimit=0
ReturnToService=2
StateSaveLocation=$state/ctld
SlurmdSpoolDir=$state/spool
SlurmctldPidFile=$state/slurmctld.pid
SlurmdPidFile=$state/slurmd.pid
SlurmctldLogFile=$state/slurmctld.log
SlurmdLogFile=$state/slurmd.log
SlurmctldPort=16817
SlurmdPort=16818
NodeName=localhost CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=local Nodes=localhost Default=YES MaxTime=INFINITE State=UP
CONF
    export SLURM_CONF="$state/slurm.conf"
    # Snakemake's jobstep executor strips SLURM_* (SLURM_CONF too) before its nested srun, so
    # jobs find the config only at the default path: link it there, never over someone else's.
    mkdir -p "$(dirname "$SYSTEM_CONF")"
    ln -sfn "$state/slurm.conf" "$SYSTEM_CONF"
    slurmctld
    slurmd -N localhost
    for _ in $(seq 60); do
        if sinfo -h -o '%T' 2>/dev/null | grep -q -E '^(idle|mixed|allocated)'; then
            echo "slurm up: $(sinfo -h -o '%P %D %T %c CPUs')"
            exit 0
        fi
        sleep 1
    done
    echo "local-cluster: slurm did not come up; see $state/*.log" >&2
    tail -5 "$state"/slurmctld.log "$state"/slurmd.log >&2 || true
    exit 1
    ;;
stop)
    stop_cluster "$state"
    ;;
env)
    env_lines
    ;;
abandoned)
    abandoned_link "${2:?config path required}"
    ;;
*)
    echo "usage: local-cluster.sh start|stop|env STATE_DIR | abandoned CONF" >&2
    exit 2
    ;;
esac
