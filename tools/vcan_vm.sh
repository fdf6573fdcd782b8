#!/usr/bin/env bash
# Run a command on a real Linux kernel with SocketCAN, on a machine whose own kernel has
# none (WSL, containers, CI runners): a user-mode Linux guest (Debian's `user-mode-linux`)
# boots as an ordinary process, mounts the host's root read-only over hostfs, brings up
# vcan0 and vcan1, runs COMMAND in the current folder and powers off. The host's Python,
# virtual environments and can-utils are there at the same paths.
#
#   tools/vcan_vm.sh [--mem SIZE] [--timeout S] [--] COMMAND [ARG ...]
#
# COMMAND's output streams to this terminal and its exit code is this script's. The
# current folder (it must lie under the git work tree or be given by VCAN_VM_RW) is
# mounted read-write; /tmp in the guest is a fresh tmpfs. The links come up with the
# kernel's default MTU, 72 (CAN FD frames pass; `ip link set vcan0 mtu 16` for classic
# only). On a machine whose kernel has SocketCAN, use tools/setup_vcan.sh instead.
# VCAN_VM_KEEP=1 keeps the exchange folder (the guest's console log) for a post-mortem.
#
# Exit codes besides COMMAND's own: 2 bad usage, 3 the guest cannot be had here,
# 124 COMMAND ran past --timeout, 125 the guest died before COMMAND finished.
#
# Hand-written: no packaged tool boots a UML guest around one command; this is the recipe
# of Debian's user-mode-linux (linux.uml with root=/dev/root rootfstype=hostfs).
set -euo pipefail

mem=2000M
timeout_s=0
while [ $# -gt 0 ]; do
  case "$1" in
    --mem) [ $# -gt 1 ] || { echo "vcan_vm: --mem needs a size such as 2000M" >&2; exit 2; }
      mem="$2"; shift 2 ;;
    --timeout) [ $# -gt 1 ] || { echo "vcan_vm: --timeout needs seconds" >&2; exit 2; }
      timeout_s="$2"; shift 2 ;;
    --) shift; break ;;
    -h|--help) sed -n '2,21p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    -*) echo "vcan_vm: unknown option $1 (see --help)" >&2; exit 2 ;;
    *) break ;;
  esac
done
[ $# -gt 0 ] || { echo "vcan_vm: no command given (see --help)" >&2; exit 2; }
case "$timeout_s" in ''|*[!0-9]*) echo "vcan_vm: --timeout takes whole seconds, not '$timeout_s'" >&2; exit 2 ;; esac

if [ "$(uname -s)" != "Linux" ] || [ "$(uname -m)" != "x86_64" ]; then
  echo "vcan_vm: user-mode Linux runs on x86_64 Linux hosts only (this is $(uname -sm))" >&2
  exit 3
fi

uml=$(command -v linux.uml || true)
if [ -z "$uml" ] || ! command -v modprobe >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "vcan_vm: installing Debian's user-mode-linux and kmod (once)" >&2
    if ! { apt-get install -y -q --no-install-recommends user-mode-linux kmod >/dev/null 2>&1 \
        || { apt-get update -q >/dev/null 2>&1 \
             && apt-get install -y -q --no-install-recommends user-mode-linux kmod >/dev/null 2>&1; }; }; then
      echo "vcan_vm: apt-get could not install user-mode-linux and kmod" >&2
      exit 3
    fi
    uml=$(command -v linux.uml || true)
  fi
fi
if [ -z "$uml" ]; then
  echo "vcan_vm: linux.uml is missing: install Debian's user-mode-linux (as root: apt-get install user-mode-linux kmod)" >&2
  exit 3
fi
moddir=$(ls -d /usr/lib/uml/modules/* 2>/dev/null | head -n 1)
if [ -z "$moddir" ] || [ ! -e "$moddir/kernel/drivers/net/can/vcan.ko" ]; then
  echo "vcan_vm: no vcan module under /usr/lib/uml/modules: reinstall user-mode-linux" >&2
  exit 3
fi

cwd=$(pwd -P)
rw="${VCAN_VM_RW:-$(git -C "$cwd" rev-parse --show-toplevel 2>/dev/null || echo "$cwd")}"
rw=$(cd "$rw" && pwd -P)
case "$cwd/" in "$rw"/*) ;; *) echo "vcan_vm: the current folder $cwd is not under $rw (set VCAN_VM_RW)" >&2; exit 2 ;; esac
for p in "$rw" "$cwd"; do
  case "$p" in *[[:space:]]*) echo "vcan_vm: hostfs cannot mount a path with spaces: $p" >&2; exit 2 ;; esac
done

# The exchange folder: the guest's init, the command, its output and exit code. It lives
# in the host's /tmp; the guest mounts it over its own fresh /tmp.
x=$(mktemp -d "${VCAN_VM_TMP:-/tmp}/vcan_vm.XXXXXX")
uml_pid=
cleanup() {
  if [ -n "$uml_pid" ] && kill -0 "$uml_pid" 2>/dev/null; then
    kill -TERM "$uml_pid" 2>/dev/null || true; sleep 0.5; kill -KILL "$uml_pid" 2>/dev/null || true
  fi
  rm -rf "$x"
}
[ -n "${VCAN_VM_KEEP:-}" ] || trap cleanup EXIT
[ -z "${VCAN_VM_KEEP:-}" ] || trap 'echo "vcan_vm: kept $x" >&2' EXIT
trap 'exit 130' INT TERM

# The command, quoted once, and the environment it runs in.
{
  printf 'cd %q || exit 125\n' "$cwd"
  while IFS='=' read -r -d '' name value; do
    case "$name" in
      ''|*[!A-Za-z0-9_]*|BASH_FUNC_*|SHLVL|PWD|OLDPWD|_) continue ;;
    esac
    printf 'export %s=%q\n' "$name" "$value"
  done < <(env -0)
  # the guest's root is read-only: caches (matplotlib's among them) go to its /tmp
  printf 'export MPLCONFIGDIR=${MPLCONFIGDIR:-/tmp/matplotlib} XDG_CACHE_HOME=${XDG_CACHE_HOME:-/tmp/cache}\n'
  printf 'exec'; printf ' %q' "$@"; printf '\n'
} > "$x/cmd.sh"

cat > "$x/init.sh" <<EOF
#!/bin/bash
# The guest's PID 1: filesystems, modules, vcan links, the command, power off.
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev 2>/dev/null
mkdir -p /dev/pts /dev/shm && mount -t devpts devpts /dev/pts && mount -t tmpfs shm /dev/shm
[ -e /dev/stdout ] || ln -s /proc/self/fd/1 /dev/stdout
[ -e /dev/stderr ] || ln -s /proc/self/fd/2 /dev/stderr
[ -e /dev/stdin ] || ln -s /proc/self/fd/0 /dev/stdin
[ -e /dev/fd ] || ln -s /proc/self/fd /dev/fd
mount -t tmpfs tmp /tmp
mount -t tmpfs run /run
mkdir -p "$x" && mount -t hostfs hostfs "$x" -o "$x"
mkdir -p "$rw" && mount -t hostfs hostfs "$rw" -o "$rw"
mkdir -p /run/modroot/lib && ln -s /usr/lib/uml/modules /run/modroot/lib/modules
ip link set lo up
status=0
for m in vcan can_raw can_bcm can_gw; do modprobe -d /run/modroot \$m || status=1; done
for link in vcan0 vcan1; do
  ip link add dev \$link type vcan && ip link set up \$link || status=1
done
hostname vcan-vm
echo "\$status" > "$x/ready"
if [ "\$status" = 0 ]; then
  bash "$x/cmd.sh" > "$x/out" 2>&1 < /dev/null
  echo \$? > "$x/rc.tmp" && mv "$x/rc.tmp" "$x/rc"
fi
sync
echo o > /proc/sysrq-trigger
sleep 5
EOF
chmod +x "$x/init.sh"
: > "$x/out"

"$uml" "mem=$mem" root=/dev/root rootfstype=hostfs rootflags=/ ro quiet \
  con0=null,fd:2 con=null "init=$x/init.sh" > "$x/console" 2>&1 < /dev/null &
uml_pid=$!

# Stream COMMAND's output while the guest runs.
tail -n +1 -f --pid="$uml_pid" "$x/out" &
tail_pid=$!
if [ "$timeout_s" -gt 0 ]; then
  # The watchdog keeps none of the caller's output open (a pipe into `tail` would wait for
  # it) and takes its sleep with it when it is stopped, so nothing outlives the script.
  (
    trap 'kill "$nap" 2>/dev/null; exit 0' TERM
    sleep "$timeout_s" & nap=$!
    wait "$nap"
    [ -e "$x/rc" ] || { echo timeout > "$x/timed_out"; kill -TERM "$uml_pid" 2>/dev/null; }
  ) < /dev/null > /dev/null 2>&1 &
  watchdog=$!
fi
wait "$uml_pid" 2>/dev/null || true
uml_pid=
wait "$tail_pid" 2>/dev/null || true
[ -z "${watchdog:-}" ] || kill "$watchdog" 2>/dev/null || true

if [ -e "$x/timed_out" ]; then
  echo "vcan_vm: the command ran past --timeout $timeout_s s; the guest was stopped" >&2
  exit 124
fi
if [ "$(cat "$x/ready" 2>/dev/null)" != 0 ]; then
  echo "vcan_vm: the guest did not bring up vcan0 and vcan1; its console said:" >&2
  tail -n 20 "$x/console" >&2
  exit 3
fi
if [ ! -e "$x/rc" ]; then
  echo "vcan_vm: the guest stopped before the command finished; its console said:" >&2
  tail -n 20 "$x/console" >&2
  exit 125
fi
exit "$(cat "$x/rc")"
