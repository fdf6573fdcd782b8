"""What a node needs of the Linux kernel's SocketCAN beyond python-can's ``SocketcanBus``.

* :func:`check_interface`: a missing or down interface as one clear error, before
  python-can opens a socket on it (python-can 4.6.1 raises a bare OSError and, when
  ``bind`` fails, leaves its socket open: :func:`close_half_open` closes it).
* :func:`enlarge_receive_buffer`: a node that falls behind a burst must not lose frames
  in the kernel (the default ``net.core.rmem_default``, 212,992 bytes, holds a few
  hundred CAN frames).
* :func:`receive_drops`: how many frames the kernel dropped at a socket whose buffer
  was full. python-can does not report it: its receive path accepts exactly one control
  message (the timestamp), so ``SO_RXQ_OVFL`` cannot be switched on beside it; the
  same counter (``sk_drops``) is read with ``getsockopt(SO_MEMINFO)`` instead.

Written here because python-can offers none of the three.
"""

from __future__ import annotations

import logging
import socket
import struct
from pathlib import Path
from types import TracebackType

import can

LOG = logging.getLogger(__name__)

__all__ = [
    "RECEIVE_BUFFER_BYTES",
    "check_interface",
    "close_half_open",
    "enlarge_receive_buffer",
    "is_socketcan",
    "receive_drops",
]

#: Receive buffer a node asks for: about 40,000 CAN frames of kernel memory (a whole run
#: of the paper example), so that a node that stalls for a while catches up later.
RECEIVE_BUFFER_BYTES = 32 * 1024 * 1024

# <asm-generic/socket.h>; the socket module names neither.
_SO_RCVBUFFORCE = 33
_SO_MEMINFO = 55
_SK_MEMINFO_DROPS = 8  # <linux/sock_diag.h>: index of sk_drops in SO_MEMINFO's array
_SK_MEMINFO_VARS = 9
_IFF_UP = 0x1


def is_socketcan(bus: can.BusABC) -> bool:
    """True for python-can's SocketCAN bus (it has a raw CAN socket of its own)."""
    sock = getattr(bus, "socket", None)
    return isinstance(sock, socket.socket) and sock.family == getattr(socket, "AF_CAN", -1)


def check_interface(channel: str, sys_net: Path = Path("/sys/class/net")) -> None:
    """Raise :class:`can.CanInitializationError` if ``channel`` is missing or down."""
    if not channel:  # python-can's "every interface" socket
        return
    link = sys_net / channel
    if not link.exists():
        raise can.CanInitializationError(
            f"no network interface {channel!r} (create it: sudo tools/setup_vcan.sh {channel}; "
            "without SocketCAN in the kernel, run inside tools/vcan_vm.sh)"
        )
    try:
        flags = int((link / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return  # sysfs unreadable: let the bus tell
    if not flags & _IFF_UP:
        raise can.CanInitializationError(
            f"interface {channel} is down (bring it up: sudo ip link set up {channel})"
        )


def close_half_open(exc: BaseException) -> None:
    """Close the socket a bus constructor that raised ``exc`` left open.

    python-can 4.6.1's ``SocketcanBus.__init__`` creates its socket, then re-raises a
    failed ``bind`` without closing it; the half-built bus is reachable only through
    the traceback's frames.
    """
    tb: TracebackType | None = exc.__traceback__
    while tb is not None:
        sock = getattr(tb.tb_frame.f_locals.get("self"), "socket", None)
        if isinstance(sock, socket.socket):
            sock.close()
        tb = tb.tb_next


def enlarge_receive_buffer(bus: can.BusABC, size: int = RECEIVE_BUFFER_BYTES) -> int:
    """Ask for a ``size``-byte receive buffer on a SocketCAN bus; the bytes granted.

    As root (CAP_NET_ADMIN) ``SO_RCVBUFFORCE`` passes ``net.core.rmem_max``; otherwise
    the kernel caps ``SO_RCVBUF`` at it, and a warning says how to raise it.
    """
    sock: socket.socket = bus.socket  # type: ignore[attr-defined]
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, size)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    granted = int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    if granted < size:  # the kernel reports twice what it books for data
        LOG.warning(
            "%s: receive buffer %d bytes, not %d (raise it: sudo sysctl "
            "net.core.rmem_max=%d); a node that falls behind may lose frames",
            bus.channel_info, granted, size, size,
        )
    return granted


def receive_drops(bus: can.BusABC) -> int | None:
    """Frames the kernel dropped at this bus's socket (its buffer full); None if unknown."""
    if not is_socketcan(bus):
        return None
    sock: socket.socket = bus.socket  # type: ignore[attr-defined]
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, 4 * _SK_MEMINFO_VARS)
    except OSError:  # a kernel before 4.6
        return None
    values = struct.unpack(f"{len(raw) // 4}I", raw[: len(raw) // 4 * 4])
    return int(values[_SK_MEMINFO_DROPS]) if len(values) > _SK_MEMINFO_DROPS else None
