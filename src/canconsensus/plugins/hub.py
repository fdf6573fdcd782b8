"""A python-can interface that joins processes on one bus through a loopback hub.

python-can's ``virtual`` bus lives in one process. A python-can-remote server can share
it between processes, but on the paper's 1,000 frames a second it takes about a core of
its own: two threads per client, a deep copy of every frame per receiver and websocket
framing (measured in docs/performance.md). On two cores that leaves the nodes too little
to keep their periods.
The hub (:mod:`canconsensus.plugins.hub_server`) does only what the virtual bus does,
in one thread: each frame a client sends goes to every other client on its channel
(and back to the sender if it asked for its own messages) whose acceptance filters
pass it, written once per receiver per turn of the hub's loop. Nothing in python-can,
python-can-remote or can-utils does this without SocketCAN, hence this module.

Usage, as any python-can bus, once a hub runs (``python -m
canconsensus.plugins.hub_server`` prints its port)::

    bus = can.Bus(interface="hub", channel="127.0.0.1:40123/seg0")

The channel is ``HOST:PORT/NAME``: the hub's loopback address (``127.0.0.1`` or
``[::1]``), its port, and the name of a bus on it (buses of different names share
nothing). As on the virtual bus, ``preserve_timestamps=True`` keeps the timestamp the
sender gave a frame (else it is stamped with ``time.time()`` when sent), and
``receive_own_messages=True`` hands the sender its own frames too (``is_rx`` False).
Acceptance filters (``can_filters``, :meth:`~can.BusABC.set_filters`) are applied by
the hub, so frames a client ignores never cross its socket; as on SocketCAN,
``set_filters`` returns once the change has taken effect (the hub confirms it within
``timeout`` seconds, 10 by default, which also bounds the connect). Other python-can keywords
(``bitrate``, ``data_bitrate``) are accepted and ignored, as the virtual bus does: a bus
on the hub has no wire timing, unless the hub was started with that bus as a timed
segment (``--timed NAME=BITRATE``), whose bitrate is the hub's; its frames then arrive
after their wire time, in arbitration order, stamped with the time their transmission
ended. ``fd=True`` marks the bus as CAN FD (:attr:`~can.BusABC.protocol`).

Wire format, both ways, after a one-line JSON hello from the client (answered by
``ok`` or ``error: ...``): records of a 16-byte little-endian header, ``kind`` (u8),
``timestamp`` (f64), ``arbitration_id`` (u32), ``flags`` (u8), ``dlc`` (u8) and
``length`` (u8), then ``length`` data bytes. Kind 1 is a frame; kind 2 (client to hub)
carries new filters as ``length``-prefixed JSON (the length as a u32 in place of the
``arbitration_id``); kind 3 (hub to client) marks where in the stream those filters took
effect.
"""

from __future__ import annotations

import collections
import json
import select
import socket
import struct
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import can

if TYPE_CHECKING:
    from can.typechecking import CanFilter, CanFilters

__all__ = ["HEADER", "LOOPBACK_HOSTS", "HubBus", "checked_filters", "pack_frame",
           "parse_channel", "unpack_frame"]

#: kind, timestamp, arbitration_id (or a filter record's length), flags, dlc, length.
HEADER = struct.Struct("<BdIBBB")
FRAME, FILTERS, FILTERS_APPLIED = 1, 2, 3
EXTENDED, REMOTE, ERROR, FD, BRS, ESI, ECHO = 1, 2, 4, 8, 16, 32, 64
#: The flags a sender may set (ECHO is the hub's).
FRAME_FLAGS = EXTENDED | REMOTE | ERROR | FD | BRS | ESI

#: The hub only listens on loopback, and a client only connects there.
LOOPBACK_HOSTS = ("127.0.0.1", "::1")

_READ_SIZE = 1 << 16
#: How long shutdown() waits for the hub to take what the bus sent (s).
_CLOSE_WAIT = 2.0
_SELECT_LIMIT = 1024  # FD_SETSIZE: select() refuses a descriptor from here on


def parse_channel(channel: object) -> tuple[str, int, str]:
    """``HOST:PORT/NAME`` as (host, port, name); ValueError naming what is wrong."""
    text = str(channel)
    address, slash, name = text.partition("/")
    host, colon, port_text = address.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not (slash and colon and name):
        raise ValueError(f"hub channel {text!r}: expected HOST:PORT/NAME, e.g. "
                         "127.0.0.1:40123/canconsensus")
    if host not in LOOPBACK_HOSTS:
        raise ValueError(f"hub channel {text!r}: the hub is on loopback only "
                         f"({' or '.join(LOOPBACK_HOSTS)}), not {host!r}")
    if not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise ValueError(f"hub channel {text!r}: port {port_text!r} is not 1 to 65535")
    return host, int(port_text), name


def checked_filters(filters: object) -> list[CanFilter] | None:
    """python-can acceptance filters as plain dicts, checked: a list of ``{"can_id": int,
    "can_mask": int[, "extended": bool]}`` (None or empty: pass everything); TypeError or
    ValueError naming what is wrong (the hub takes them from JSON: anything may come)."""
    if filters is None:
        return None
    if not isinstance(filters, list | tuple):
        raise TypeError(f"filters must be a list, not {type(filters).__name__}")
    out: list[CanFilter] = []
    for f in filters:
        if not isinstance(f, dict):
            raise TypeError(f"a filter must be a dict, not {type(f).__name__}")
        for key in ("can_id", "can_mask"):
            value = f.get(key)
            if type(value) is not int or not 0 <= value < 1 << 29:
                raise ValueError(f"filter {key} must be an integer 0 to 0x1FFFFFFF, "
                                 f"not {value!r}")
        checked: CanFilter = {"can_id": f["can_id"], "can_mask": f["can_mask"]}
        if f.get("extended") is not None:
            if not isinstance(f["extended"], bool):
                raise ValueError(f"filter extended must be true or false, not "
                                 f"{f['extended']!r}")
            checked["extended"] = f["extended"]
        out.append(checked)
    return out or None


def filter_table(
    filters: Sequence[CanFilter] | None,
) -> tuple[tuple[int, int, bool | None], ...] | None:
    """:func:`checked_filters` as (can_id & mask, mask, extended or None); None passes all."""
    if not filters:
        return None
    return tuple((f["can_id"] & f["can_mask"], f["can_mask"], f.get("extended"))
                 for f in filters)


def passes(table: tuple[tuple[int, int, bool | None], ...] | None, aid: int,
           extended: bool) -> bool:
    """Whether a frame passes a :func:`filter_table` (python-can's own rule)."""
    if table is None:
        return True
    for can_id, mask, ext in table:
        if (ext is None or ext == extended) and aid & mask == can_id:
            return True
    return False


def pack_frame(msg: can.Message, timestamp: float, *, echo: bool = False) -> bytes:
    """One frame record: the header and the data (``echo``: the sender's own frame)."""
    flags = ((EXTENDED if msg.is_extended_id else 0) | (REMOTE if msg.is_remote_frame else 0)
             | (ERROR if msg.is_error_frame else 0) | (FD if msg.is_fd else 0)
             | (BRS if msg.bitrate_switch else 0) | (ESI if msg.error_state_indicator else 0)
             | (ECHO if echo else 0))
    data = bytes(msg.data) if msg.data else b""
    return HEADER.pack(FRAME, timestamp, msg.arbitration_id, flags, msg.dlc,
                       len(data)) + data


def unpack_frame(buf: bytes | bytearray, pos: int, channel: str | None = None) -> can.Message:
    """The frame record at ``buf[pos:]`` (whole: the caller checked its length)."""
    _, stamp, aid, flags, dlc, n = HEADER.unpack_from(buf, pos)
    start = pos + HEADER.size
    return can.Message(
        timestamp=stamp, arbitration_id=aid, is_extended_id=bool(flags & EXTENDED),
        is_remote_frame=bool(flags & REMOTE), is_error_frame=bool(flags & ERROR),
        is_fd=bool(flags & FD), bitrate_switch=bool(flags & BRS),
        error_state_indicator=bool(flags & ESI), dlc=dlc, data=bytes(buf[start:start + n]),
        channel=channel, is_rx=not flags & ECHO, check=False)


class HubBus(can.BusABC):
    """A client of the loopback hub: see the module's docstring."""

    def __init__(
        self,
        channel: str | None = None,
        can_filters: CanFilters | None = None,
        *,
        receive_own_messages: bool = False,
        preserve_timestamps: bool = False,
        fd: bool = False,
        timeout: float = 10.0,
        **kwargs: Any,
    ) -> None:
        try:
            host, port, name = parse_channel(channel)
        except ValueError as exc:
            raise can.CanInitializationError(str(exc)) from None
        self.channel_info = f"hub {host}:{port}/{name}"
        self.channel_name = name
        self.preserve_timestamps = preserve_timestamps
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        # each frame with whether the hub filtered it by the filters python-can has now
        # (frames sent before new filters took effect there are filtered here too)
        self._queue: collections.deque[tuple[can.Message, bool]] = collections.deque()
        self._buffer = bytearray()
        self._pending_filters = 0  # filter changes the hub has not confirmed yet
        self._timeout = timeout
        try:
            filters = checked_filters(can_filters)
        except (TypeError, ValueError) as exc:
            raise can.CanInitializationError(f"hub channel {channel}: {exc}") from None
        try:
            sock = socket.create_connection((host, port), timeout=timeout)
        except OSError as exc:
            raise can.CanInitializationError(
                f"hub {host}:{port}: cannot connect ({exc.strerror or exc})") from None
        self._sock = sock
        # select(): a timeout in microseconds (poll's is in milliseconds, rounded up,
        # which a paced node's short waits would feel), but it takes descriptors below
        # FD_SETSIZE only; in a process with more files open, poll
        self._poll: select.poll | None = None
        if sock.fileno() >= _SELECT_LIMIT:
            self._poll = select.poll()
            self._poll.register(sock, select.POLLIN)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            # fd and the bitrates, for a timed bus on the hub to check against its own
            hello = {"channel": name, "receive_own_messages": bool(receive_own_messages),
                     "filters": filters, "fd": bool(fd), "bitrate": kwargs.get("bitrate"),
                     "data_bitrate": kwargs.get("data_bitrate")}
            sock.sendall(json.dumps(hello).encode() + b"\n")
            reply = self._read_line(timeout)
            sock.settimeout(None)
        except BaseException:
            sock.close()
            raise
        if reply != "ok":
            sock.close()
            raise can.CanInitializationError(f"hub {host}:{port}: {reply}")
        self._parse()  # frames that came with the answer
        # the hub already has the filters given here; BusABC's set_filters must not
        # send them again
        self._opening = True
        super().__init__(channel=str(channel), can_filters=can_filters, **kwargs)
        self._opening = False

    def _read_line(self, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while b"\n" not in self._buffer:
            self._sock.settimeout(max(0.001, deadline - time.monotonic()))
            try:
                chunk = self._sock.recv(_READ_SIZE)
            except TimeoutError:
                return "no answer to the hello"
            if not chunk:
                return "closed the connection"
            self._buffer += chunk
        line, _, rest = bytes(self._buffer).partition(b"\n")
        self._buffer = bytearray(rest)
        return line.decode("utf-8", "replace").strip()

    def _apply_filters(self, filters: CanFilters | None) -> None:
        if getattr(self, "_opening", False):
            return
        body = json.dumps(checked_filters(filters)).encode()
        self._pending_filters += 1
        # what is queued was filtered by the old filters: python-can applies the new ones
        self._queue = collections.deque((msg, False) for msg, _ in self._queue)
        try:
            self._sock.sendall(HEADER.pack(FILTERS, 0.0, len(body), 0, 0, 0) + body)
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: {exc}") from None
        # As setsockopt(CAN_RAW_FILTER) on SocketCAN, the change has taken effect when
        # this returns: a frame another client sends from now on meets the new filters
        # in the hub. (Returning at once, a frame sent just after could reach the hub
        # first and be filtered by the old ones: CI lost two frames so.) Frames that
        # come meanwhile are queued, to be filtered here.
        deadline = time.monotonic() + self._timeout
        while self._pending_filters:
            wait = deadline - time.monotonic()
            if wait <= 0 or not self._read(wait):
                raise can.CanOperationError(
                    f"{self.channel_info}: the hub did not confirm the new filters "
                    f"within {self._timeout:g} s")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError(f"{self.channel_info}: the bus is shut down")
        stamp = msg.timestamp if self.preserve_timestamps else time.time()
        try:
            self._sock.sendall(pack_frame(msg, stamp))
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: {exc}") from None

    def _parse(self) -> None:
        buf = self._buffer
        size = HEADER.size
        pos = 0
        end = len(buf)
        channel = self.channel_name
        unpack = HEADER.unpack_from
        append = self._queue.append
        while end - pos >= size:
            kind, _, _, _, _, n = unpack(buf, pos)
            if end - pos < size + n:
                break
            if kind == FRAME:
                append((unpack_frame(buf, pos, channel), not self._pending_filters))
            elif kind == FILTERS_APPLIED:
                self._pending_filters -= 1
            pos += size + n
        if pos:
            del buf[:pos]

    def _read(self, wait: float | None) -> bool:
        """Read and parse what the hub sent within ``wait`` seconds; False if nothing."""
        if self._poll is not None:
            if not self._poll.poll(None if wait is None else wait * 1000.0):
                return False
        elif not select.select([self._sock], [], [], wait)[0]:
            return False
        try:
            chunk = self._sock.recv(_READ_SIZE)
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: {exc}") from None
        if not chunk:
            raise can.CanOperationError(f"{self.channel_info}: the hub closed the bus")
        self._buffer += chunk
        self._parse()
        return True

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._is_shutdown:
            raise can.CanOperationError(f"{self.channel_info}: the bus is shut down")
        queue = self._queue
        deadline = None if timeout is None else time.monotonic() + timeout
        while not queue:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not self._read(wait):
                return None, False
            queue = self._queue
        # filtered by the hub, unless it was sent before the filters python-can has now
        # took effect there (python-can then applies them here)
        return queue.popleft()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        # A close with frames from the hub still unread resets the connection, and the
        # frames this bus sent that the hub had not read yet are lost (up to half of a
        # burst). So: the end of what it sent, then wait for the hub to close its side.
        sock = self._sock
        try:
            sock.shutdown(socket.SHUT_WR)
            sock.settimeout(_CLOSE_WAIT)
            while sock.recv(_READ_SIZE):
                pass
        except OSError:  # gone already, or the hub did not answer in time
            pass
        finally:
            sock.close()
