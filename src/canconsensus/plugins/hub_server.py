"""The loopback hub that :class:`~canconsensus.plugins.hub.HubBus` clients meet on.

One thread, one ``selectors`` loop: each turn reads what every ready client sent, hands
each frame to the other clients of its bus whose filters pass it (and back to its
sender if it asked), and then writes each receiver's frames in one ``send``. A frame is
never decoded: the hub reads its header (ID and flags, for the filters) and copies its
bytes. Order is kept per sender, and frames from one read are handed on in the order
they came.

A bus named with ``--timed NAME=BITRATE[/DATA_BITRATE]`` is instead a timed segment on
the wall clock (:class:`~canconsensus.plugins.timedbus.TimedBus`, ``clock="wall"``; CAN FD
with a data bitrate): each client gets its own timed bus on it in the hub, the frames it
sends are queued there and arbitrate, and each receiver gets them when their wire time
has passed, stamped with their end time. The hub's loop sleeps until the next
transmission ends (``select``, microseconds, not epoll's milliseconds).

Run it as ``python -m canconsensus.plugins.hub_server [--host 127.0.0.1] [--port 0]
[--timed NAME=BITRATE[/DATA_BITRATE] ...]``: it prints ``hub listening on HOST:PORT`` once
it listens (port 0: a free one), and runs until SIGTERM or SIGINT. It binds loopback only.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import selectors
import signal
import socket
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import FrameType
from typing import TYPE_CHECKING, NamedTuple

import can

from canconsensus.plugins.hub import (
    ECHO,
    EXTENDED,
    FILTERS,
    FILTERS_APPLIED,
    FRAME,
    FRAME_FLAGS,
    HEADER,
    LOOPBACK_HOSTS,
    checked_filters,
    filter_table,
    pack_frame,
    passes,
    unpack_frame,
)

if TYPE_CHECKING:
    from can.typechecking import CanFilter

    from canconsensus.plugins.timedbus import TimedBus

__all__ = ["CannotListenError", "Hub", "JoinRefusedError", "TimedSpec", "main", "open_hub",
           "parse_timed", "serve_until_signalled"]

_READ_SIZE = 1 << 16
#: The longest data field a frame can have (CAN FD).
MAX_DATA = 64
#: What a client may have waiting to be sent to it before the hub gives up on it: a
#: client that stops reading must not fill the hub's memory.
OUTBOX_LIMIT = 1 << 28
_APPLIED = HEADER.pack(FILTERS_APPLIED, 0.0, 0, 0, 0, 0)
#: A hello (or a filter record) longer than this is not one.
_HELLO_LIMIT = 1 << 20
#: Where a record's flags byte is (after kind, timestamp and arbitration_id).
_FLAGS_AT = 13
#: How long the loop waits when nothing is due: how soon it sees close().
_IDLE_WAIT = 0.5
#: Clients the hub takes at most, and the file descriptors its select() can watch.
MAX_CLIENTS = 256
MAX_FD = 1000
#: How long a connection may take to send its hello (s).
HELLO_WAIT = 10.0
#: How long the timed bus of a client that left may take to send what it had queued (s),
#: and how often the hub looks meanwhile.
LEAVING_LIMIT = 1.0
_LEAVING_WAIT = 0.002


class TimedSpec(NamedTuple):
    """A bus the hub models as a timed segment: its bitrate, and CAN FD's data bitrate."""

    bitrate: int
    data_bitrate: int | None = None


def parse_timed(text: str) -> tuple[str, TimedSpec]:
    """``NAME=BITRATE[/DATA_BITRATE]`` as (name, spec); ValueError naming what is wrong."""
    name, eq, rates = text.partition("=")
    bitrate, slash, data = rates.partition("/")
    if not (name and eq and bitrate.isdigit() and (not slash or data.isdigit())):
        raise ValueError(f"--timed {text!r}: expected NAME=BITRATE[/DATA_BITRATE], e.g. "
                         "canconsensus=500000 or canconsensus=500000/2000000")
    if int(bitrate) <= 0 or (slash and int(data) <= 0):
        raise ValueError(f"--timed {text!r}: a bitrate must be positive")
    return name, TimedSpec(int(bitrate), int(data) if slash else None)


def _load_json(data: bytes) -> object:
    """JSON from a client: ValueError for anything that is not plain JSON (Infinity and
    NaN, or nesting deep enough to exhaust the stack)."""

    def refuse(constant: str) -> object:
        raise ValueError(f"{constant} is not a JSON number")

    try:
        return json.loads(data, parse_constant=refuse)
    except RecursionError:
        raise ValueError("nested too deeply") from None


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    opened_at: float  # time.monotonic() of the connection: a hello is due within HELLO_WAIT
    closed: bool = False
    channel: str | None = None  # None until the hello
    own: bool = False
    fd: bool = False
    table: tuple[tuple[int, int, bool | None], ...] | None = None
    inbox: bytearray = field(default_factory=bytearray)
    outbox: bytearray = field(default_factory=bytearray)
    writing: bool = False  # registered for EVENT_WRITE (what it has left to send)
    bus: TimedBus | None = None  # its bus on a timed segment
    refused: int = 0  # frames its timed bus refused (bus-off, FD on a classic segment)


class Hub:
    """The hub's state and loop (``serve()``); ``close()`` ends it."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0,
                 timed: Mapping[str, TimedSpec] | None = None) -> None:
        if host not in LOOPBACK_HOSTS:
            raise ValueError(f"the hub binds loopback only ({' or '.join(LOOPBACK_HOSTS)}), "
                             f"not {host!r}")
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._listener = socket.socket(family, socket.SOCK_STREAM)
        try:
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            self._listener.listen(64)
        except OSError:
            self._listener.close()
            raise
        # close() writes here, so that serve() ends at once, from a signal handler or
        # another thread, not at the end of its select's wait
        try:
            self._wake, self._waker = socket.socketpair()
        except OSError:
            self._listener.close()
            raise
        for end in (self._wake, self._waker):
            end.setblocking(False)
        if max(self._listener.fileno(), self._wake.fileno(), self._waker.fileno()) >= MAX_FD:
            for sock in (self._listener, self._wake, self._waker):
                sock.close()
            raise OSError(errno.EMFILE, f"this process has {MAX_FD} files open already "
                          "(the hub's select() takes descriptors below that)")
        self._listener.setblocking(False)
        self.address: tuple[str, int] = self._listener.getsockname()[:2]
        # select(): a timeout in microseconds (epoll rounds up to milliseconds, which
        # would hold every timed frame up to a millisecond); a hub has few clients
        self._selector = selectors.SelectSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._selector.register(self._wake, selectors.EVENT_READ, None)
        self._clients: list[_Client] = []
        self._channels: dict[str, list[_Client]] = {}
        self._timed = dict(timed or {})
        self._timed_clients: list[_Client] = []
        # the timed buses of clients that have left, until the frames they queued have
        # been on the wire (a node's last frames, sent just before it closed): each with
        # when to give up on that
        self._leaving: list[tuple[TimedBus, float]] = []
        self._accepting = True
        self._running = True
        self._serving = False
        self._closed = False

    @property
    def where(self) -> str:
        """``HOST:PORT`` as a hub channel spells it (``[::1]:PORT`` for IPv6)."""
        host, port = self.address
        return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

    def close(self) -> None:
        """End :meth:`serve`, which closes every socket (a hub that is not serving closes
        them at once). Safe from a signal handler: it sets a flag and wakes the loop,
        which ends between two records, with every client's state whole."""
        self._running = False
        if not self._serving:
            self._close_all()
            return
        with contextlib.suppress(OSError):  # full already, or closed: woken either way
            self._waker.send(b"x")

    def _close_all(self) -> None:
        if self._closed:
            return
        self._closed = True
        for client in list(self._clients):
            self._drop(client)
        for bus, _ in self._leaving:
            bus.shutdown()
        self._leaving.clear()
        self._selector.close()
        self._listener.close()
        self._wake.close()
        self._waker.close()

    def serve(self) -> None:
        """Carry frames until :meth:`close` (or an exception: the sockets close either way)."""
        self._serving = True
        try:
            self._loop()
        finally:
            self._serving = False
            self._close_all()

    def _loop(self) -> None:
        select = self._selector.select
        dirty: set[_Client] = set()
        next_sweep = time.monotonic() + HELLO_WAIT
        while self._running:
            wait = self._next_delivery() if self._timed_clients else _IDLE_WAIT
            if self._leaving:
                wait = min(wait, _LEAVING_WAIT)
            for key, events in select(wait):
                client = key.data
                if client is None:
                    if key.fileobj is self._listener:
                        self._accept()
                    continue  # else woken by close(): self._running is False
                try:
                    if events & selectors.EVENT_READ:
                        self._read(client, dirty)
                    if events & selectors.EVENT_WRITE:
                        dirty.add(client)
                except Exception as exc:  # a bug of ours must not end the bus for all
                    self._say(f"closed a client of bus {client.channel!r} on an internal "
                              f"error: {type(exc).__name__}: {exc}")
                    self._drop(client)
            for client in self._timed_clients:
                self._take_delivered(client, dirty)
            for client in dirty:
                self._flush(client)
                if not client.closed and len(client.outbox) > OUTBOX_LIMIT:
                    self._say(f"a client of bus {client.channel!r} fell more than "
                              f"{OUTBOX_LIMIT:,} bytes behind; closed it")
                    self._drop(client)
            dirty.clear()
            if self._leaving:
                self._see_off()
            now = time.monotonic()
            if now >= next_sweep:
                next_sweep = now + HELLO_WAIT
                for client in [c for c in self._clients
                               if c.channel is None and now - c.opened_at > HELLO_WAIT]:
                    self._drop(client)  # connected, and no hello: not a bus

    def _see_off(self) -> None:
        """Shut down the buses of clients that left once their segment has sent what was
        queued (or their time is up); what they receive meanwhile is nobody's."""
        now = time.monotonic()
        staying = []
        for bus, give_up in self._leaving:
            bus.inbox.clear()
            if bus.segment.pending() and now < give_up:
                staying.append((bus, give_up))
            else:
                bus.shutdown()
        self._leaving = staying

    @staticmethod
    def _say(line: str) -> None:
        print(f"hub: {line}", file=sys.stderr, flush=True)

    def _next_delivery(self) -> float:
        """Seconds until the next transmission on a timed segment ends (at most idle); 0
        if a frame waits in a client's bus already."""
        wait = _IDLE_WAIT
        seen: set[int] = set()
        for client in self._timed_clients:
            segment = client.bus.segment  # type: ignore[union-attr]
            if id(segment) in seen:
                continue
            seen.add(id(segment))
            # (reading the segment's time catches it up with the wall clock: what ended
            # since the last look is delivered now, into the inboxes checked below)
            end = segment.next_delivery_ticks()
            if end is not None:
                until = max(end - segment.now_ticks, 0) / segment.ticks_per_second
                wait = min(wait, until)
        if any(client.bus.inbox for client in self._timed_clients):  # type: ignore[union-attr]
            return 0.0
        return wait

    def _take_delivered(self, client: _Client, dirty: set[_Client]) -> None:
        """What a timed segment has delivered to ``client``'s bus, into its outbox."""
        bus = client.bus
        assert bus is not None
        if not bus.inbox:
            # _next_delivery caught every segment up at the top of this turn; what ends
            # later comes next turn. (A recv(0) on every timed client, each taking its
            # segment's lock to catch it up again, cost 7% of the hub's CPU on the paper
            # paced: 150 against 140 ticks a run, the mean of six each.)
            return
        recv = bus.recv
        outbox = client.outbox
        start = len(outbox)
        while (msg := recv(0)) is not None:
            outbox += pack_frame(msg, msg.timestamp, echo=not msg.is_rx)
        if len(outbox) != start:
            dirty.add(client)

    def _accept(self) -> None:
        try:
            sock, _ = self._listener.accept()
        except (BlockingIOError, InterruptedError, ConnectionAbortedError):
            return
        except OSError as exc:  # out of file descriptors: wait for a client to leave
            self._say(f"cannot accept a client: {exc.strerror or exc}")
            self._pause_accepting()
            return
        if len(self._clients) >= MAX_CLIENTS or sock.fileno() >= MAX_FD:
            why = (f"the hub has {len(self._clients)} clients, as many as it takes"
                   if len(self._clients) >= MAX_CLIENTS else
                   f"the hub's process has {MAX_FD} files open, as many as its select() "
                   "takes")
            with contextlib.suppress(OSError):
                sock.send(f"error: {why}\n".encode())
            sock.close()
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = _Client(sock, time.monotonic())
        self._clients.append(client)
        self._selector.register(sock, selectors.EVENT_READ, client)

    def _pause_accepting(self) -> None:
        if self._accepting:
            self._accepting = False
            self._selector.unregister(self._listener)

    def _drop(self, client: _Client) -> None:
        if client.closed:
            return
        client.closed = True
        client.outbox.clear()  # nobody's now (and perhaps many MiB)
        self._selector.unregister(client.sock)
        client.sock.close()
        self._clients.remove(client)
        if client.channel is not None:
            self._channels[client.channel].remove(client)
        if client.bus is not None:
            self._timed_clients.remove(client)
            # its frames still queued go out first, as a controller's would (shut down now,
            # its bus would drop them: a plant's closing SYNC was lost so)
            self._leaving.append((client.bus, time.monotonic() + LEAVING_LIMIT))
            client.bus = None
        if not self._accepting and not self._closed:  # a file descriptor is free again
            self._accepting = True
            self._selector.register(self._listener, selectors.EVENT_READ, None)

    def _read(self, client: _Client, dirty: set[_Client]) -> None:
        try:
            chunk = client.sock.recv(_READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._drop(client)
            return
        inbox = client.inbox
        inbox += chunk
        if client.channel is None and not self._hello(client, dirty):
            return
        size = HEADER.size
        unpack = HEADER.unpack_from
        pos, end = 0, len(inbox)
        peers = self._channels[client.channel] if client.channel is not None else []
        while end - pos >= size:
            kind, _stamp, aid, flags, _dlc, n = unpack(inbox, pos)
            body = aid if kind == FILTERS else n
            if body > _HELLO_LIMIT or (kind == FRAME and n > MAX_DATA) or kind not in (
                    FRAME, FILTERS):
                self._drop(client)  # not a record of ours: what else it sent is noise
                return
            stop = pos + size + body
            if stop > end:
                break
            if kind == FRAME and client.bus is not None:
                self._send_timed(client, unpack_frame(inbox, pos))
            elif kind == FRAME:
                record = inbox[pos:stop]
                record[_FLAGS_AT] = flags & FRAME_FLAGS  # ECHO is the hub's to set
                extended = bool(flags & EXTENDED)
                for peer in peers:
                    if not passes(peer.table, aid, extended):
                        continue
                    if peer is not client:
                        peer.outbox += record
                    elif client.own:
                        peer.outbox += record
                        peer.outbox[len(peer.outbox) - len(record) + _FLAGS_AT] |= ECHO
                    else:
                        continue
                    dirty.add(peer)
            else:  # FILTERS
                try:
                    filters = checked_filters(_load_json(bytes(inbox[pos + size:stop])))
                except (TypeError, ValueError) as exc:
                    self._say(f"closed a client of bus {client.channel!r}: bad filters "
                              f"({exc})")
                    self._drop(client)
                    return
                client.table = filter_table(filters)
                if client.bus is not None:
                    client.bus.set_filters(filters)
                client.outbox += _APPLIED
                dirty.add(client)
            pos = stop
        del inbox[:pos]

    def _hello(self, client: _Client, dirty: set[_Client]) -> bool:
        inbox = client.inbox
        line_end = inbox.find(b"\n")
        if line_end < 0:
            if len(inbox) > _HELLO_LIMIT:
                self._drop(client)
            return False
        try:
            hello = _parse_hello(bytes(inbox[:line_end]), self._timed)
        except (TypeError, ValueError, JoinRefusedError) as exc:
            why = exc if isinstance(exc, JoinRefusedError) else f"bad hello ({exc})"
            client.outbox += f"error: {why}\n".encode()
            self._flush(client)
            self._drop(client)
            return False
        del inbox[:line_end + 1]
        client.own, client.fd = hello.own, hello.fd
        client.table = filter_table(hello.filters)
        if hello.spec is not None:
            client.bus = self._timed_bus(hello.channel, hello.spec, hello.own, hello.filters)
            self._timed_clients.append(client)
        client.channel = hello.channel
        self._channels.setdefault(hello.channel, []).append(client)
        client.outbox += b"ok\n"
        dirty.add(client)
        return True

    def _timed_bus(self, channel: str, spec: TimedSpec, own: bool,
                   filters: Sequence[CanFilter] | None) -> TimedBus:
        # imported only by a hub that has a timed segment: the plain hub stays light
        from canconsensus.plugins.timedbus import TimedBus

        # made as the segment is (CAN FD or not), whatever the client: the hub itself
        # refuses an FD frame from a client that did not open with fd=True
        return TimedBus(
            channel=f"hub-{id(self)}-{channel}", bitrate=spec.bitrate,
            fd=spec.data_bitrate is not None, data_bitrate=spec.data_bitrate,
            receive_own_messages=own, can_filters=filters, clock="wall")

    def _send_timed(self, client: _Client, msg: can.Message) -> None:
        assert client.bus is not None
        if msg.is_fd and not client.fd:
            why = "its bus was opened without fd=True: it cannot send a CAN FD frame"
        else:
            try:
                client.bus.send(msg)
            except (can.CanError, ValueError) as exc:
                why = str(exc)
            else:
                return
        # as a controller would: the frame is not sent (bus-off, an FD frame on a
        # classic segment); said once per client, the count kept
        client.refused += 1
        if client.refused == 1:
            self._say(f"bus {client.channel!r} refused a frame: {why}")

    def _flush(self, client: _Client) -> None:
        if client.closed or not (client.outbox or client.writing):
            return
        try:
            sent = client.sock.send(client.outbox)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._drop(client)
            return
        del client.outbox[:sent]
        writing = bool(client.outbox)
        if writing != client.writing:
            client.writing = writing
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if writing else 0)
            self._selector.modify(client.sock, events, client)


class JoinRefusedError(Exception):
    """A hello the hub understood and turns down (a timed bus it does not match)."""


class _Hello(NamedTuple):
    channel: str
    own: bool
    fd: bool
    filters: list[CanFilter] | None
    spec: TimedSpec | None  # the bus's, if it is a timed segment


def _parse_hello(line: bytes, timed: Mapping[str, TimedSpec]) -> _Hello:
    """A client's hello, checked (TypeError or ValueError: not a hello; JoinRefusedError:
    a timed bus it does not match, as TimedBus refuses a join)."""
    hello = _load_json(line)
    if not isinstance(hello, dict):
        raise TypeError(f"a JSON object, not {type(hello).__name__}")
    channel = hello.get("channel")
    if not isinstance(channel, str) or not channel:
        raise ValueError("no bus name")
    filters = checked_filters(hello.get("filters"))
    fd = hello.get("fd", False)
    if not isinstance(fd, bool):
        raise TypeError(f"fd must be true or false, not {fd!r}")
    spec = timed.get(channel)
    if spec is not None:
        bitrate, data_bitrate = hello.get("bitrate"), hello.get("data_bitrate")
        if fd and spec.data_bitrate is None:
            raise JoinRefusedError(f"bus {channel!r} is classic CAN: cannot join it with "
                                   "fd=True")
        if bitrate is not None and bitrate != spec.bitrate:
            raise JoinRefusedError(f"bus {channel!r} runs at {spec.bitrate} bit/s; cannot "
                                   f"join it at {bitrate} bit/s")
        if fd and data_bitrate is not None and data_bitrate != spec.data_bitrate:
            raise JoinRefusedError(f"bus {channel!r} has its data phase at "
                                   f"{spec.data_bitrate} bit/s; cannot join it at "
                                   f"{data_bitrate} bit/s")
    return _Hello(channel, bool(hello.get("receive_own_messages")), fd, filters, spec)


class CannotListenError(OSError):
    """The hub cannot listen where it was asked to (a port in use, a missing address)."""


def open_hub(host: str, port: int, timed: Sequence[str] = ()) -> Hub:
    """The hub that ``--host``, ``--port`` and the ``--timed`` texts ask for, as both
    front ends (this module's and ``canconsensus hub``) take them: ValueError for a bad
    value, :class:`CannotListenError` if it cannot listen, each one line naming the flag."""
    if not 0 <= port < 65536:
        raise ValueError(f"--port {port}: not 0 to 65535")
    specs = dict(parse_timed(text) for text in timed)
    try:
        return Hub(host, port, specs)
    except OSError as exc:
        raise CannotListenError(
            f"--port {port}: cannot listen on {host}: {exc.strerror or exc}") from None


def serve_until_signalled(hub: Hub) -> int | None:
    """Serve until SIGTERM or SIGINT (then the signal's number) or the hub's own end
    (None). The handler only closes the hub, which ends between two records (raising
    there instead left a client's timed bus half dropped, never shut down)."""
    got: list[int] = []

    def stop(signum: int, _frame: FrameType | None) -> None:
        got.append(signum)
        hub.close()

    previous = {signum: signal.signal(signum, stop) for signum in (signal.SIGTERM,
                                                                   signal.SIGINT)}
    try:
        hub.serve()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    return got[0] if got else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m canconsensus.plugins.hub_server",
        description="A loopback hub for python-can's 'hub' interface (one bus per name).")
    parser.add_argument("--host", default="127.0.0.1", choices=LOOPBACK_HOSTS)
    parser.add_argument("--port", type=int, default=0, help="0 (default): a free port")
    parser.add_argument("--timed", action="append", default=[], metavar="NAME=BITRATE[/DATA]",
                        help="make bus NAME a timed segment at BITRATE (CAN FD: /DATA_BITRATE)")
    args = parser.parse_args(argv)
    try:
        hub = open_hub(args.host, args.port, args.timed)
    except CannotListenError as exc:
        print(f"hub: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        parser.error(str(exc))
    print(f"hub listening on {hub.where}", flush=True)
    serve_until_signalled(hub)  # asked to stop: a clean end, status 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
