#!/usr/bin/env bash
# Set up SocketCAN virtual buses for site emulation: load the vcan module, add the
# links and bring them up. Usage: sudo tools/setup_vcan.sh [vcan0 [vcan1 ...]]
# (vcan1 is for scenarios with can.plant_io = "separate").
set -euo pipefail
links=("$@")
[ ${#links[@]} -gt 0 ] || links=(vcan0)

if [ "$(uname -s)" != "Linux" ]; then
  echo "setup_vcan: SocketCAN exists only on Linux (this is $(uname -s))" >&2
  exit 2
fi
if ! command -v ip >/dev/null 2>&1; then
  echo "setup_vcan: the 'ip' command is missing: install iproute2" >&2
  exit 2
fi
if ! grep -qw vcan /proc/modules 2>/dev/null; then
  if ! modprobe vcan 2>/dev/null; then
    echo "setup_vcan: this kernel cannot load the vcan module (no SocketCAN support here," >&2
    echo "  or not root). Run as root on a Linux box with CONFIG_CAN_VCAN, or use" >&2
    echo "  'canconsensus run --processes' which crosses processes over loopback instead." >&2
    exit 3
  fi
fi
for link in "${links[@]}"; do
  if ! ip link show "$link" >/dev/null 2>&1; then
    ip link add dev "$link" type vcan
  fi
  ip link set up "$link"
  echo "setup_vcan: $link is up"
done
