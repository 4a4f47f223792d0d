#!/usr/bin/env bash
# Bring up a SocketCAN interface for amdrive.
#
#   can-setup.sh can0 [BITRATE]     a real CAN interface (default 500000 bit/s), restart-ms 100
#   can-setup.sh vcan0 --virtual    a virtual vcan interface (bench, simulator; needs the vcan
#                                   kernel module, which this machine's kernel does not have)
#   add --dry-run to print the commands instead of running them.
#
# Idempotent: an interface that is already up is taken down and set up again.
set -euo pipefail

usage() {
    echo "usage: $0 IFACE [BITRATE|--virtual] [--dry-run]" >&2
    exit 2
}

[[ $# -ge 1 ]] || usage
iface=$1
shift
bitrate=500000
virtual=0
dry=0
for arg in "$@"; do
    case $arg in
        --virtual) virtual=1 ;;
        --dry-run) dry=1 ;;
        ''|*[!0-9]*) usage ;;
        *) bitrate=$arg ;;
    esac
done
[[ $iface =~ ^[A-Za-z][A-Za-z0-9_.-]{0,14}$ ]] || { echo "bad interface name: $iface" >&2; exit 2; }
if (( bitrate < 10000 || bitrate > 1000000 )); then
    echo "bitrate $bitrate out of range 10000..1000000" >&2
    exit 2
fi

run() {
    if (( dry )); then
        echo "$*"
    else
        "$@"
    fi
}

exists() {
    (( dry )) && return 1
    ip link show "$iface" >/dev/null 2>&1
}

if (( virtual )); then
    run modprobe vcan
    exists || run ip link add dev "$iface" type vcan
    run ip link set "$iface" up
else
    if exists; then
        run ip link set "$iface" down
    fi
    run ip link set "$iface" type can bitrate "$bitrate" restart-ms 100
    run ip link set "$iface" txqueuelen 1000
    run ip link set "$iface" up
fi
