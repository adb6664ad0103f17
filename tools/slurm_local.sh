#!/usr/bin/env bash
# A real one-node Slurm on this machine, to try `tools/sweep.py --backend slurm` and to test it.
#
#   sudo tools/slurm_local.sh up       # install (Debian/Ubuntu, apt) and start munged, slurmctld, slurmd
#   tools/slurm_local.sh status        # the node and the queue
#   sudo tools/slurm_local.sh down     # cancel every job, stop the Slurm daemons, remove the slurm.conf of `up`
#   sudo tools/slurm_local.sh install  # only install the packages
#
# Needs root (apt-get, and SlurmUser=root) and no systemd. `up` writes /etc/slurm/slurm.conf (one
# node: this machine with all its cores, one partition "debug"), which `down` removes again, and keeps
# Slurm's state, spool, logs and pid files in $SLURM_LOCAL_DIR (default /tmp/slurm_local), which it
# wipes at each start: stale state would bring back old jobs. `up` on a running Slurm changes nothing;
# `down` then `up` starts afresh. The installed packages stay (remove them with apt-get if you like).
# Exit status 3: Slurm cannot be installed here (not root, no apt-get, apt failed).
set -euo pipefail

DIR=${SLURM_LOCAL_DIR:-/tmp/slurm_local}
CONF=/etc/slurm/slurm.conf
MARK="# written by tools/slurm_local.sh"
PACKAGES=(slurmctld slurmd slurm-client munge)

say() { echo "slurm_local: $*"; }
die() { echo "slurm_local: error: $1" >&2; exit "${2:-1}"; }
alive() { [[ -f $1 ]] && kill -0 "$(cat "$1")" 2>/dev/null; }

stop() {  # the daemon of a pid file, waiting up to 10 s for it to exit
    alive "$1" || return 0
    local pid
    pid=$(cat "$1")
    kill "$pid"
    for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || return 0; sleep 0.1; done
}

install_packages() {
    if command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v sbatch >/dev/null \
        && command -v munged >/dev/null; then
        return 0
    fi
    [[ $(id -u) == 0 ]] || die "installing Slurm needs root (apt-get); run it with sudo" 3
    command -v apt-get >/dev/null || die "no apt-get: install slurmctld, slurmd, slurm-client and munge yourself" 3
    say "installing ${PACKAGES[*]}"
    local log
    log=$(mktemp)
    export DEBIAN_FRONTEND=noninteractive
    # the package lists may be missing or stale on a fresh machine: update them if the first try fails
    if ! apt-get install -y -q --no-install-recommends "${PACKAGES[@]}" >"$log" 2>&1; then
        if ! { apt-get update -q && apt-get install -y -q --no-install-recommends "${PACKAGES[@]}"; } >"$log" 2>&1; then
            tail -n 5 "$log" >&2
            rm -f "$log"
            die "apt-get install ${PACKAGES[*]} failed" 3
        fi
    fi
    rm -f "$log"
}

start_munge() {
    if [[ ! -f /etc/munge/munge.key ]]; then  # the package's post-install usually made it
        mungekey -c -k /etc/munge/munge.key
        chown munge:munge /etc/munge/munge.key
    fi
    install -d -o munge -g munge -m 0755 /run/munge
    if ! alive /run/munge/munged.pid; then
        runuser -u munge -- munged
        touch "$DIR/munged.ours"  # `down` stops it again
    fi
    munge -n | unmunge >/dev/null || die "munge does not work (see /var/log/munge/munged.log)"
}

write_conf() {
    if [[ -f $CONF ]] && ! grep -qF "$MARK" "$CONF"; then
        die "$CONF exists and was not written by this script; not touching it"
    fi
    local host node
    host=$(hostname -s)
    node=$(slurmd -C | head -n 1)  # NodeName=<host> CPUs=... RealMemory=...
    mkdir -p /etc/slurm
    cat >"$CONF" <<EOF
$MARK: a one-node Slurm for trying the sweep locally
ClusterName=local
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
AuthType=auth/munge
# a requeued job waits this long before it starts again (default 120 s)
AuthInfo=cred_expire=10
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
# look at the queue every 2 s (default 60 s / 30 s): a requeued job starts soon after it may
SchedulerParameters=sched_interval=2,bf_interval=2
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
MailProg=/bin/true
ReturnToService=2
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/slurmctld.log
SlurmdLogFile=$DIR/slurmd.log
$node
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
}

up() {
    if alive "$DIR/slurmctld.pid" && alive "$DIR/slurmd.pid" && sinfo -h >/dev/null 2>&1; then
        say "already up: $(sinfo -h -N -o '%N %t, %c CPUs, partition %P')"
        return 0
    fi
    [[ $(id -u) == 0 ]] || die "starting Slurm needs root; run it with sudo" 3
    install_packages
    down quiet
    rm -rf "$DIR"
    mkdir -p "$DIR/state" "$DIR/spool"
    start_munge
    write_conf
    slurmctld
    slurmd
    local state=""
    for _ in $(seq 100); do  # ~0.5 s on this kind of machine
        state=$(sinfo -h -N -o %t 2>/dev/null || true)
        [[ $state == idle ]] && break
        sleep 0.1
    done
    [[ $state == idle ]] || die "the node did not come up (state '${state}'); see $DIR/slurmctld.log and $DIR/slurmd.log"
    say "up: $(sinfo -h -N -o '%N %t, %c CPUs, partition %P'); state in $DIR"
}

down() {
    # killing slurmd does not kill running jobs: cancel them first and let them end
    if alive "$DIR/slurmctld.pid"; then
        scancel --partition=debug 2>/dev/null || true  # root: everyone's jobs, else one's own
        for _ in $(seq 300); do
            [[ -z $(squeue -h -o %i 2>/dev/null) ]] && break
            sleep 0.1
        done
    fi
    stop "$DIR/slurmd.pid"
    stop "$DIR/slurmctld.pid"
    [[ -f $DIR/munged.ours ]] && stop /run/munge/munged.pid
    rm -f "$DIR/munged.ours"
    if [[ -w $CONF ]] && grep -qF "$MARK" "$CONF"; then rm -f "$CONF"; fi  # ours: nothing of it is left behind
    [[ ${1:-} == quiet ]] || say "down"
}

status() {
    sinfo -N -o '%N %t %c %P' && squeue
}

case ${1:-} in
    up) up ;;
    down) down ;;
    status) status ;;
    install) install_packages ;;
    *) echo "usage: $0 up|down|status|install" >&2; exit 2 ;;
esac
