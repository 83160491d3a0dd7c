#!/usr/bin/env bash
# Test hosts on one machine: H network namespaces linked through a bridge (issue 18).
#
#   bash deploy/netns.sh up H [NAME]     create NAME-br (the bridge) and NAME-h0 .. NAME-h<H-1>
#   bash deploy/netns.sh down H [NAME]   remove them (missing ones are skipped)
#   bash deploy/netns.sh cut I [NAME]    ip link set down host I's link (a partition)
#   bash deploy/netns.sh join I [NAME]   ip link set up host I's link (rejoin)
#   bash deploy/netns.sh addr I [NAME]   print host I's address
#   bash deploy/netns.sh check           exit 0 when namespaces can be made here, else print why, exit 1
#
# NAME defaults to "sp". Host I lives in namespace NAME-hI with loopback up and one veth end
# "eth0" at 10.231.0.(10+I)/24; the other end (NAME-vI) sits on the bridge "br0" inside the
# namespace NAME-br. Every address and the bridge live inside namespaces this script creates:
# the machine's own namespace gets no interface, address or route. Needs root (CAP_NET_ADMIN).
set -euo pipefail

SUBNET="${SPLATPILOT_NETNS_SUBNET:-10.231.0}"
cmd="${1:-}"; n="${2:-}"; name="${3:-sp}"

addr() { echo "$SUBNET.$((10 + $1))"; }

case "$cmd" in
  up)
    [[ "$n" =~ ^[0-9]+$ && "$n" -ge 1 && "$n" -le 32 ]] || { echo "netns.sh up: H must be 1..32" >&2; exit 2; }
    ip netns add "$name-br"
    ip -n "$name-br" link set lo up
    ip -n "$name-br" link add br0 type bridge
    ip -n "$name-br" link set br0 up
    for ((i = 0; i < n; i++)); do
      ns="$name-h$i"
      ip netns add "$ns"
      ip -n "$ns" link set lo up
      ip -n "$ns" link add eth0 type veth peer name "$name-v$i" netns "$name-br"
      ip -n "$name-br" link set "$name-v$i" master br0
      ip -n "$name-br" link set "$name-v$i" up
      ip -n "$ns" addr add "$(addr "$i")/24" dev eth0
      ip -n "$ns" link set eth0 up
    done
    ;;
  down)
    [[ "$n" =~ ^[0-9]+$ ]] || { echo "netns.sh down: H must be a number" >&2; exit 2; }
    for ((i = 0; i < n; i++)); do ip netns del "$name-h$i" 2>/dev/null || true; done
    ip netns del "$name-br" 2>/dev/null || true
    ;;
  cut)  ip -n "$name-h$n" link set eth0 down ;;
  join) ip -n "$name-h$n" link set eth0 up ;;
  addr) addr "$n" ;;
  check)
    probe="sp-probe-$$"
    if ! out=$(ip netns add "$probe" 2>&1); then
      echo "cannot create network namespaces here: ${out:-ip netns add failed} (needs root / CAP_NET_ADMIN)"
      exit 1
    fi
    if ! out=$(ip -n "$probe" link add a0 type veth peer name a1 2>&1); then
      ip netns del "$probe" || true
      echo "cannot create veth pairs in a namespace: $out"
      exit 1
    fi
    ip netns del "$probe"
    ;;
  *) sed -n '2,16p' "$0"; exit 2 ;;
esac
