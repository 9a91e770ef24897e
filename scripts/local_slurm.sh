#!/usr/bin/env bash
# A single-node SLURM cluster on this machine, for the grid's SLURM tests (tests/test_grid.py) and for trying
# `scripts/grid.py --executor slurm` without a cluster. Needs root: it installs Debian's slurm-wlm and munge when
# they are missing, and runs munged, slurmctld and slurmd on the local host.
#
#   bash scripts/local_slurm.sh start   # prints `export SLURM_CONF=...` on stdout as its last line, logs on stderr
#   bash scripts/local_slurm.sh stop
#   bash scripts/local_slurm.sh status  # exit status 0 when it runs and takes jobs
#   bash scripts/local_slurm.sh env     # prints the export line only
#
# Its configuration, state, spool and logs live in $RANKIRL_SLURM_DIR (default /tmp/rankirl-slurm). `start` is
# idempotent: a cluster that already answers is left as it is; daemons that died are started again. Accounting is
# off (no slurmdbd): sacct says so, and squeue and scontrol answer as usual.
set -euo pipefail
DIR=${RANKIRL_SLURM_DIR:-/tmp/rankirl-slurm}
CONF=$DIR/slurm.conf
export SLURM_CONF=$CONF

log() { echo "local_slurm: $*" >&2; }

alive() {  # alive PIDFILE: the process it names runs
  [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null
}

node_idle() {  # the node takes jobs (idle, or mixed / allocated while jobs run)
  sinfo -h -o %T 2>/dev/null | grep -qE '^(idle|mixed|allocated|completing)'
}

install() {
  local missing=()
  for tool in munged slurmctld slurmd sbatch; do command -v "$tool" > /dev/null || missing+=("$tool"); done
  [ ${#missing[@]} -eq 0 ] && return
  if [ "$(id -u)" -ne 0 ]; then
    log "error: ${missing[*]} missing and not root; install slurm-wlm and munge (apt-get install slurm-wlm munge)"
    exit 1
  fi
  log "installing slurm-wlm and munge (apt-get)"
  # policy-rc.d may refuse the packages' service starts (containers): harmless, this script starts them itself
  { apt-get update -q \
      && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends slurm-wlm munge; } \
    > "$DIR/apt.log" 2>&1 || { log "error: apt-get install slurm-wlm munge failed; see $DIR/apt.log"; exit 1; }
}

write_conf() {
  local host node
  host=$(hostname -s)
  # the node's real CPUs and memory, as slurmd sees them (its first line; the second is its uptime)
  node=$(slurmd -C | head -n 1)
  mkdir -p "$DIR/state" "$DIR/spool"
  cat > "$CONF.tmp" <<EOF
# written by scripts/local_slurm.sh: one node, the local host, for tests
ClusterName=rankirl
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/slurmctld.log
SlurmdLogFile=$DIR/slurmd.log
SlurmctldPort=${RANKIRL_SLURMCTLD_PORT:-6817}
SlurmdPort=${RANKIRL_SLURMD_PORT:-6818}
# no cgroups in a container: track a job's processes through /proc, bind no tasks to CPUs
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
MpiDefault=none
ReturnToService=2
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
# a finished job stays visible to squeue / scontrol this long (there is no accounting database)
MinJobAge=600
$node State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
  mv "$CONF.tmp" "$CONF"
}

start_munge() {
  if munge -n < /dev/null 2> /dev/null | unmunge > /dev/null 2>&1; then return; fi
  mkdir -p /run/munge /var/log/munge /var/lib/munge
  chown munge:munge /run/munge /var/log/munge /var/lib/munge 2> /dev/null || true
  if [ ! -f /etc/munge/munge.key ]; then
    mungekey --create 2> /dev/null || create-munge-key -f
    chown munge:munge /etc/munge/munge.key
  fi
  if id munge > /dev/null 2>&1; then runuser -u munge -- munged; else munged --force; fi
  touch "$DIR/started_munged"  # so that stop ends only a munged this script started
  for _ in $(seq 50); do
    munge -n < /dev/null 2> /dev/null | unmunge > /dev/null 2>&1 && return
    sleep 0.2
  done
  log "error: munged does not answer; see /var/log/munge/munged.log"
  exit 1
}

start() {
  mkdir -p "$DIR"
  install
  if running; then
    log "already running ($CONF)"
    echo "export SLURM_CONF=$CONF"
    return
  fi
  write_conf
  start_munge
  alive "$DIR/slurmctld.pid" || slurmctld -i
  alive "$DIR/slurmd.pid" || slurmd
  for _ in $(seq 120); do
    if node_idle; then
      log "running: $(sinfo -h -o '%P %D node(s) %T, %c CPUs')"
      echo "export SLURM_CONF=$CONF"
      return
    fi
    sleep 0.5
  done
  # a node that came back from an earlier stop may be marked down: resume it once
  scontrol update nodename="$(hostname -s)" state=resume 2> /dev/null || true
  sleep 2
  node_idle && { echo "export SLURM_CONF=$CONF"; return; }
  log "error: the node did not come up; see $DIR/slurmctld.log and $DIR/slurmd.log"
  sinfo >&2 || true
  exit 1
}

stop() {
  local pidfile
  for pidfile in "$DIR/slurmd.pid" "$DIR/slurmctld.pid"; do
    if alive "$pidfile"; then
      kill "$(cat "$pidfile")"
      for _ in $(seq 50); do alive "$pidfile" || break; sleep 0.2; done
      ! alive "$pidfile" || kill -9 "$(cat "$pidfile")" 2> /dev/null || true
    fi
  done
  if [ -f "$DIR/started_munged" ]; then
    munged --stop 2> /dev/null || kill "$(cat /run/munge/munged.pid 2> /dev/null)" 2> /dev/null || true
    rm -f "$DIR/started_munged"
  fi
  log "stopped"
}

running() {
  [ -f "$CONF" ] && alive "$DIR/slurmctld.pid" && alive "$DIR/slurmd.pid" && node_idle
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  status) running ;;
  env) echo "export SLURM_CONF=$CONF" ;;
  *) echo "usage: scripts/local_slurm.sh start|stop|status|env" >&2; exit 2 ;;
esac
