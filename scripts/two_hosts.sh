#!/bin/sh
# Rehearse the two-host run on one machine (docs/two_hosts.md): host A runs the planner, host B
# the stereo sensor, the filter and the robot, over UDPv4. A and B are two network namespaces
# joined by a veth pair (10.77.0.1 and 10.77.0.2), made inside a private network and mount
# namespace: they reach nothing but each other, and all of it is gone when this script ends.
#
#   scripts/two_hosts.sh [--loss PERCENT] [--until-complete] MISSION POLICY
#       The rehearsal. Starts stereo_sensor and kf on B, the planner on A, then robot_sim on
#       B; each node's output goes to $LOG_DIR/<node>.log (default ./two_hosts_logs). Runs
#       until Ctrl-C or SIGTERM, or with --until-complete until the planner logs 'mission
#       complete' (then exit 0; exit 1 if the planner ended before that).
#   scripts/two_hosts.sh [--loss PERCENT] --run COMMAND [ARG...]
#       Sets up A and B and runs COMMAND inside (it starts processes with `ip netns exec A|B
#       ...`); the hosts last as long as COMMAND does. The tests use this form.
#
# --loss PERCENT drops that share of the packets arriving over the link, on both hosts (an
# nftables rule `numgen random mod 100 < PERCENT drop`; needs nft, Debian package nftables).
# Environment: ROS_DOMAIN_ID (default 42), TIME_SCALE (robot_sim, a float, default 20.0), LOG_DIR,
# ACTIVELOC_BIN (folder of the node executables; default: PATH, else ./.venv/bin).
# Needs root, unshare (util-linux) and ip (iproute2).
set -eu

usage() {
  sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//' >&2
  exit 2
}

if [ -z "${ACTIVELOC_TWO_HOSTS_INSIDE:-}" ]; then
  case "${1:-}" in -h|--help) usage ;; esac
  [ "$(id -u)" -eq 0 ] || { echo "two_hosts.sh: needs root (network namespaces)" >&2; exit 3; }
  for tool in unshare ip; do
    command -v "$tool" >/dev/null 2>&1 || { echo "two_hosts.sh: $tool not found" >&2; exit 3; }
  done
  # Private network and mount namespaces: the veth pair and /run/netns exist only in there.
  ACTIVELOC_TWO_HOSTS_INSIDE=1 exec unshare -n -m --propagation private sh "$0" "$@"
fi

loss=0
until_complete=0
mode=rehearsal
while [ "$#" -gt 0 ]; do
  case "$1" in
    --loss) [ "$#" -ge 2 ] || usage; loss="$2"; shift 2 ;;
    --until-complete) until_complete=1; shift ;;
    --run) mode=run; shift; break ;;
    -h|--help) usage ;;
    --) shift; break ;;
    -*) echo "two_hosts.sh: unknown option $1" >&2; usage ;;
    *) break ;;
  esac
done
case "$loss" in
  ''|*[!0-9]*) echo "two_hosts.sh: --loss must be a whole percentage 0..100, not '$loss'" >&2
               exit 2 ;;
esac
[ "$loss" -le 100 ] || { echo "two_hosts.sh: --loss $loss is above 100" >&2; exit 2; }
if [ "$mode" = run ]; then
  [ "$#" -ge 1 ] || { echo "two_hosts.sh: --run needs a COMMAND" >&2; exit 2; }
else
  [ "$#" -eq 2 ] || usage
fi
if [ "$loss" -gt 0 ] && ! command -v nft >/dev/null 2>&1; then
  echo "two_hosts.sh: --loss needs nft (Debian package nftables)" >&2
  exit 3
fi

# --- the two hosts (DESIGN.md section 5) ---------------------------------------------------
mkdir -p /run/netns
mount -t tmpfs tmpfs /run/netns  # private to this mount namespace
ip link set lo up
ip netns add A
ip netns add B
ip link add vA type veth peer name vB
ip link set vA netns A
ip link set vB netns B
ip -n A addr add 10.77.0.1/24 dev vA
ip -n B addr add 10.77.0.2/24 dev vB
for host in A B; do
  ip -n "$host" link set "v$host" up
  ip -n "$host" link set lo up
  # DDS discovery multicasts (239.255.0.1): the default route sends it over the link.
  ip -n "$host" route add default dev "v$host"
done
if [ "$loss" -gt 0 ]; then
  # Input on each host's end of the link, so both directions lose packets; traffic within
  # a host (loopback) is spared. 'seen' counts what arrived before the drop rule.
  for host in A B; do
    ip netns exec "$host" nft -f - <<EOF
table inet activeloc_loss {
  counter seen {}
  counter dropped {}
  chain input {
    type filter hook input priority 0; policy accept;
    iifname "v$host" counter name seen
    iifname "v$host" numgen random mod 100 < $loss counter name dropped drop
  }
}
EOF
  done
fi

# UDPv4 between the hosts, multicast discovery on the link's subnet, one domain.
export FASTDDS_BUILTIN_TRANSPORTS=UDPv4
export ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-42}"
unset FASTRTPS_DEFAULT_PROFILES_FILE FASTDDS_DEFAULT_PROFILES_FILE ROS_STATIC_PEERS

if [ "$mode" = run ]; then
  exec "$@"
fi

# --- the rehearsal -------------------------------------------------------------------------
# A mission file (made absolute: the nodes run from this folder too) or a preset name.
if [ -e "$1" ]; then mission="$(realpath "$1")"; else mission="$1"; fi
policy="$(realpath "$2")"
bin="${ACTIVELOC_BIN:-}"
if [ -z "$bin" ]; then
  if command -v planner_node >/dev/null 2>&1; then
    bin="$(dirname "$(command -v planner_node)")"
  else
    bin="$(cd "$(dirname "$0")/.." && pwd)/.venv/bin"
  fi
fi
[ -x "$bin/planner_node" ] || { echo "two_hosts.sh: no planner_node in $bin" >&2; exit 3; }
logs="${LOG_DIR:-./two_hosts_logs}"
mkdir -p "$logs"
export ROS_LOG_DIR="$logs/ros_log" PYTHONUNBUFFERED=1 RCUTILS_COLORIZED_OUTPUT=0
pids=''

start() {  # start HOST NODE ARG...: the node's output goes to $logs/NODE.log
  host="$1" node="$2"
  shift 2
  ip netns exec "$host" "$bin/${node}_node" --ros-args -p "mission:=$mission" "$@" \
    >"$logs/$node.log" 2>&1 </dev/null &
  pids="$pids $!"
  echo "host $host: ${node}_node (pid $!), log $logs/$node.log"
}

stop() {
  trap - INT TERM EXIT
  # Background jobs of a non-interactive shell ignore SIGINT: stop the nodes with SIGTERM.
  for pid in $pids; do kill -TERM "$pid" 2>/dev/null || true; done
  for pid in $pids; do wait "$pid" 2>/dev/null || true; done
}
trap 'stop; exit 130' INT
trap 'stop; exit 143' TERM
trap stop EXIT

echo "hosts: A = 10.77.0.1 (planner), B = 10.77.0.2 (stereo_sensor, kf, robot_sim);" \
  "ROS_DOMAIN_ID=$ROS_DOMAIN_ID, UDPv4, loss $loss %"
start B stereo_sensor
start B kf
start A planner -p "policy_file:=$policy"
planner_pid="${pids##* }"
# The robot last: the planner cannot decide before it has a robot pose, so by then the other
# nodes have had a start-up's time to discover each other.
start B robot_sim -p "time_scale:=${TIME_SCALE:-20.0}"

if [ "$until_complete" -eq 0 ]; then
  wait
  exit 0
fi
# Follow the planner's log until it says the mission is complete (or the planner ends).
fifo="$(mktemp -d)/planner"
mkfifo "$fifo"
tail -n +1 -f --pid="$planner_pid" "$logs/planner.log" >"$fifo" &
tail_pid=$!
if grep -q 'mission complete' <"$fifo"; then
  kill "$tail_pid" 2>/dev/null || true
  rm -rf "$(dirname "$fifo")"
  echo "planner: $(grep -m1 'mission complete' "$logs/planner.log")"
  exit 0
fi
rm -rf "$(dirname "$fifo")"
echo "two_hosts.sh: the planner ended before the mission was complete (see $logs/planner.log)" >&2
exit 1
