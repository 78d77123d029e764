#!/usr/bin/env bash
# Run a command in a private network namespace that has only loopback, with multicast routed to lo.
#
# Why: python-can's udp_multicast interface gives CAN frames between processes at native speed without
# kernel CAN support, but multicast must never reach a real network. Inside `unshare -n` the only
# interface is lo, so nothing can leave; protocol.can_transport refuses udp_multicast unless it sees
# exactly that (socket.if_nameindex() == lo only).
#
# Usage: tools/netns_run.sh <command> [args...]      (needs root or unprivileged user namespaces)
# Exit status: the command's; 126 if the namespace cannot be created.
# Exports GRIND_NETNS=1 to the command (informational; the transport relies on detection).
set -u
if [[ $# -lt 1 ]]; then
    echo "usage: $0 <command> [args...]" >&2
    exit 2
fi
if [[ $(id -u) -eq 0 ]]; then
    ns=(unshare --net)
else
    ns=(unshare --user --map-root-user --net)
fi
# shellcheck disable=SC2016
exec "${ns[@]}" -- bash -c '
    ip link set lo up || exit 126
    ip route add 224.0.0.0/4 dev lo || exit 126
    export GRIND_NETNS=1
    exec "$@"' netns_run "$@" || exit 126
