"""The loopback hub and its python-can interface (``hub``): real sockets on 127.0.0.1."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from canconsensus.plugins import hub_server
from canconsensus.plugins.hub import HEADER, HubBus
from canconsensus.plugins.hub_server import Hub, TimedSpec, parse_timed
from canconsensus.sim.processes import hub_server as hub_process


@pytest.fixture
def hub() -> Iterator[str]:
    """A hub serving in a thread of this process; its ``HOST:PORT``."""
    server = Hub("127.0.0.1", 0)
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    yield f"127.0.0.1:{server.address[1]}"
    server.close()
    thread.join(5)


def _bus(address: str, name: str = "seg", **kwargs: object) -> HubBus:
    return HubBus(f"{address}/{name}", **kwargs)  # type: ignore[arg-type]


def _drain(bus: can.BusABC, timeout: float = 0.3) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout)) is not None:
        out.append(msg)
    return out


@contextlib.contextmanager
def _hub_command(*args: str) -> Iterator[subprocess.Popen[str]]:
    """``canconsensus hub ARGS`` running, its stderr a pipe; killed if still running."""
    proc = subprocess.Popen([sys.executable, "-m", "canconsensus", "hub", *args],
                            stderr=subprocess.PIPE, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stderr is not None:
            proc.stderr.close()


FRAMES = [
    can.Message(timestamp=1.25, arbitration_id=0x10, data=b"\x01\x02", is_extended_id=False),
    can.Message(timestamp=2.5, arbitration_id=0x1ABCDE0F, data=bytes(8), is_extended_id=True),
    can.Message(timestamp=3.0, arbitration_id=0x7FF, is_remote_frame=True, dlc=6,
                is_extended_id=False),
    can.Message(timestamp=4.0, arbitration_id=0x123, data=bytes(range(64)), is_fd=True,
                bitrate_switch=True, error_state_indicator=True, is_extended_id=False),
    can.Message(timestamp=5.0, arbitration_id=0x55, data=b"", is_extended_id=False),
    can.Message(timestamp=6.0, is_error_frame=True, arbitration_id=0x20000004, dlc=8,
                data=bytes(8)),
]


def test_every_kind_of_frame_crosses_unchanged(hub: str) -> None:
    a = _bus(hub, preserve_timestamps=True, fd=True)
    b = _bus(hub, fd=True)
    try:
        for msg in FRAMES:
            a.send(msg)
        got = [b.recv(2.0) for _ in FRAMES]
        for sent, came in zip(FRAMES, got, strict=True):
            assert came is not None
            assert came.equals(sent, timestamp_delta=0.0, check_channel=False,
                               check_direction=False), (sent, came)
            assert came.is_rx
            assert came.channel == "seg"
        assert b.recv(0.1) is None
        assert a.recv(0.1) is None  # not its own, unless asked
    finally:
        a.shutdown()
        b.shutdown()


def test_timestamps_are_the_send_time_unless_preserved(hub: str) -> None:
    a = _bus(hub)
    b = _bus(hub)
    try:
        before = time.time()
        a.send(can.Message(timestamp=7.0, arbitration_id=1, is_extended_id=False))
        msg = b.recv(2.0)
        assert msg is not None
        assert before <= msg.timestamp <= time.time()
    finally:
        a.shutdown()
        b.shutdown()


def test_own_frames_come_back_only_when_asked(hub: str) -> None:
    a = _bus(hub, receive_own_messages=True)
    b = _bus(hub)
    try:
        a.send(can.Message(arbitration_id=0x42, data=b"x", is_extended_id=False))
        echo, other = a.recv(2.0), b.recv(2.0)
        assert echo is not None
        assert other is not None
        assert echo.arbitration_id == other.arbitration_id == 0x42
        assert not echo.is_rx
        assert other.is_rx
        b.send(can.Message(arbitration_id=0x43, is_extended_id=False))
        assert [m.arbitration_id for m in _drain(a)] == [0x43]
        assert _drain(b) == []
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.slow
def test_buses_of_different_names_share_nothing(hub: str) -> None:
    a, b, c = _bus(hub, "one"), _bus(hub, "one"), _bus(hub, "two")
    try:
        a.send(can.Message(arbitration_id=1, is_extended_id=False))
        c.send(can.Message(arbitration_id=2, is_extended_id=False))
        assert [m.arbitration_id for m in _drain(b)] == [1]
        assert [m.arbitration_id for m in _drain(a)] == []
        assert [m.arbitration_id for m in _drain(c)] == []
    finally:
        for bus in (a, b, c):
            bus.shutdown()


@pytest.mark.slow
def test_the_hub_applies_the_filters_given_at_open_and_later(hub: str) -> None:
    a = _bus(hub)
    b = _bus(hub, can_filters=[{"can_id": 0x10, "can_mask": 0x7FF, "extended": False}])
    try:
        for aid in (0x10, 0x11, 0x12):
            a.send(can.Message(arbitration_id=aid, is_extended_id=False))
        a.send(can.Message(arbitration_id=0x10, is_extended_id=True))  # an extended 0x10
        assert [(m.arbitration_id, m.is_extended_id) for m in _drain(b)] == [(0x10, False)]

        b.set_filters([{"can_id": 0x12, "can_mask": 0x7FF}])  # either ID length
        for aid in (0x10, 0x12):
            a.send(can.Message(arbitration_id=aid, is_extended_id=False))
        a.send(can.Message(arbitration_id=0x12, is_extended_id=True))
        assert [(m.arbitration_id, m.is_extended_id) for m in _drain(b)] == [
            (0x12, False), (0x12, True)]
        # once the hub has applied them, it alone filters: what crosses is only what passes
        for _ in range(50):
            a.send(can.Message(arbitration_id=0x10, is_extended_id=False))
        a.send(can.Message(arbitration_id=0x12, is_extended_id=False))
        msg, filtered = b._recv_internal(2.0)
        assert msg is not None
        assert msg.arbitration_id == 0x12
        assert filtered
        assert _drain(b) == []

        b.set_filters(None)
        a.send(can.Message(arbitration_id=0x10, is_extended_id=False))
        assert [m.arbitration_id for m in _drain(b)] == [0x10]
    finally:
        a.shutdown()
        b.shutdown()


def test_new_filters_have_taken_effect_when_set_filters_returns(hub: str) -> None:
    # as setsockopt on SocketCAN: a frame sent by another client after set_filters
    # returns meets the new filters in the hub (CI once lost both frames of the test
    # above, when they reached the hub before b's new filters)
    a = _bus(hub)
    b = _bus(hub, can_filters=[{"can_id": 0x10, "can_mask": 0x7FF}])
    try:
        for i in range(30):
            aid = 0x11 + i % 2
            b.set_filters([{"can_id": aid, "can_mask": 0x7FF}])
            assert b._pending_filters == 0
            a.send(can.Message(arbitration_id=aid, data=bytes([i]), is_extended_id=False))
            msg = b.recv(2.0)
            assert msg is not None, i
            assert (msg.arbitration_id, msg.data) == (aid, bytearray([i]))
        assert _drain(b, 0.1) == []
    finally:
        a.shutdown()
        b.shutdown()


def test_many_frames_keep_their_order(hub: str) -> None:
    a = _bus(hub, preserve_timestamps=True)
    b = _bus(hub)
    try:
        n = 5000
        for i in range(n):
            a.send(can.Message(timestamp=float(i), arbitration_id=i % 0x800,
                               data=i.to_bytes(4, "little"), is_extended_id=False))
        got = []
        while len(got) < n:
            msg = b.recv(5.0)
            assert msg is not None, len(got)
            got.append(msg)
        assert [int.from_bytes(m.data, "little") for m in got] == list(range(n))
        assert [m.timestamp for m in got] == [float(i) for i in range(n)]
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize(("channel", "why"), [
    (None, "expected HOST:PORT/NAME"),
    ("127.0.0.1:4000", "expected HOST:PORT/NAME"),
    ("127.0.0.1/x", "expected HOST:PORT/NAME"),
    ("192.0.2.1:4000/x", "loopback only"),
    ("localhost:4000/x", "loopback only"),
    ("127.0.0.1:0/x", "is not 1 to 65535"),
    ("127.0.0.1:port/x", "is not 1 to 65535"),
])
def test_a_bad_channel_is_refused_before_connecting(channel: str | None, why: str) -> None:
    with pytest.raises(can.CanInitializationError, match=why):
        HubBus(channel)


def test_no_hub_at_the_address_is_one_clear_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound, not listening: nobody answers there
        with pytest.raises(can.CanInitializationError, match="cannot connect"):
            HubBus(f"127.0.0.1:{port}/x")


def test_the_hub_refuses_to_listen_beyond_loopback() -> None:
    with pytest.raises(ValueError, match="loopback only"):
        Hub("0.0.0.0")
    with pytest.raises(SystemExit):
        hub_server.main(["--host", "0.0.0.0"])


def test_a_port_in_use_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        assert hub_server.main(["--port", str(s.getsockname()[1])]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("hub: --port ")
    assert ": cannot listen on 127.0.0.1: " in err
    assert "\n" not in err


def _raw(address: str) -> socket.socket:
    host, port = address.rsplit(":", 1)
    return socket.create_connection((host, int(port)), timeout=5)


def test_a_bad_hello_is_answered_and_closed(hub: str) -> None:
    for hello in (b"nonsense\n", b'{"channel": ""}\n', b'{"channel": "x", "filters": 3}\n'):
        with _raw(hub) as s:
            s.sendall(hello)
            reply = s.makefile("rb").read()
        assert reply.startswith(b"error: bad hello"), (hello, reply)


def test_a_client_that_sends_garbage_is_dropped_and_the_rest_go_on(hub: str) -> None:
    a, b = _bus(hub), _bus(hub)
    try:
        with _raw(hub) as s:
            s.sendall(b'{"channel": "seg"}\n')
            assert s.recv(3) == b"ok\n"
            s.sendall(HEADER.pack(9, 0.0, 0, 0, 0, 0))  # no such record
            assert s.recv(100) == b""  # closed by the hub
            # a frame claiming more than 64 data bytes is garbage too
        with _raw(hub) as s:
            s.sendall(b'{"channel": "seg"}\n')
            assert s.recv(3) == b"ok\n"
            s.sendall(HEADER.pack(1, 0.0, 5, 0, 8, 200) + bytes(200))
            assert s.recv(100) == b""
        assert _drain(b) == []
        a.send(can.Message(arbitration_id=5, is_extended_id=False))
        assert [m.arbitration_id for m in _drain(b)] == [5]
    finally:
        a.shutdown()
        b.shutdown()


def test_a_client_that_reads_nothing_is_closed_not_kept_forever(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(hub_server, "OUTBOX_LIMIT", 4096)
    server = Hub("127.0.0.1", 0)
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    address = f"127.0.0.1:{server.address[1]}"
    a, b = _bus(address), _bus(address)
    try:
        # small socket buffers, so that what b leaves unread piles up in the hub
        b._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        for client in server._channels["seg"]:
            client.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        frame = can.Message(arbitration_id=1, data=bytes(64), is_fd=True, is_extended_id=False)
        for _ in range(2000):  # 160 kB
            a.send(frame)
        time.sleep(0.5)
        def drain_all() -> None:
            for _ in range(2000):
                b.recv(2.0)

        with pytest.raises(can.CanOperationError, match="the hub closed the bus"):
            drain_all()
        err = capsys.readouterr().err
        assert "a client of bus 'seg' fell more than 4,096 bytes behind; closed it" in err
        a.send(frame)  # a stays on
    finally:
        a.shutdown()
        b.shutdown()
        server.close()
        thread.join(5)


def test_a_bus_whose_hub_ends_says_so() -> None:
    with hub_process() as address:
        a = _bus(address)
    try:
        with pytest.raises(can.CanOperationError, match="the hub closed the bus"):
            a.recv(5.0)
    finally:
        a.shutdown()


@pytest.mark.slow
def test_the_hub_process_carries_frames_between_processes(tmp_path: object) -> None:
    script = (
        "import sys, can\n"
        "bus = can.Bus(interface='hub', channel=sys.argv[1])\n"
        "msg = bus.recv(10)\n"
        "bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, data=msg.data,"
        " is_extended_id=False))\n"
        "bus.shutdown()\n"
    )
    import subprocess
    import sys

    with hub_process() as address:
        bus = can.Bus(interface="hub", channel=f"{address}/x")
        try:
            child = subprocess.Popen([sys.executable, "-c", script, f"{address}/x"])
            # the child's bus is on the hub once a frame of ours reaches it: resend until
            # its answer comes
            answer = None
            deadline = time.monotonic() + 60
            while answer is None and time.monotonic() < deadline:
                bus.send(can.Message(arbitration_id=0x100, data=b"hi", is_extended_id=False))
                answer = bus.recv(0.5)
            assert child.wait(30) == 0
        finally:
            bus.shutdown()
    assert answer is not None
    assert answer.arbitration_id == 0x101
    assert bytes(answer.data) == b"hi"


def test_the_hub_listens_on_ipv6_loopback_too() -> None:
    if not socket.has_ipv6:
        pytest.skip("this Python has no IPv6")
    try:
        server = Hub("::1", 0)
    except OSError as exc:
        pytest.skip(f"no IPv6 loopback here ({exc.strerror})")
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    assert server.where.startswith("[::1]:")
    a, b = _bus(server.where), _bus(server.where)
    try:
        a.send(can.Message(arbitration_id=9, is_extended_id=False))
        assert [m.arbitration_id for m in _drain(b)] == [9]
    finally:
        a.shutdown()
        b.shutdown()
        server.close()
        thread.join(5)


@pytest.mark.slow
def test_the_hub_command_serves_until_interrupted(tmp_path: object) -> None:
    import signal

    with _hub_command() as proc:
        assert proc.stderr is not None
        line = proc.stderr.readline()
        assert line.startswith("hub listening on 127.0.0.1:"), line
        where = line.split()[3].rstrip(";")
        assert f"-i hub -c {where}/canconsensus" in line
        a, b = _bus(where), _bus(where)
        a.send(can.Message(arbitration_id=3, is_extended_id=False))
        assert [m.arbitration_id for m in _drain(b)] == [3]
        a.shutdown()
        b.shutdown()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 130
        assert proc.stderr.read().strip() == "canconsensus: interrupted"


def test_the_hub_command_ends_cleanly_on_sigterm() -> None:
    import signal

    with _hub_command("--timed", "c=500000") as proc:
        assert proc.stderr is not None
        where = proc.stderr.readline().split()[3].rstrip(";")
        bus = _bus(where, "c")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert proc.stderr.read() == ""
        bus.shutdown()


def test_the_hub_command_on_a_port_in_use_is_one_line() -> None:
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = subprocess.run([sys.executable, "-m", "canconsensus", "hub", "--port", str(port)],
                              capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 1
    assert proc.stderr.strip() == (f"canconsensus hub: error: --port {port}: cannot listen "
                                   "on 127.0.0.1: Address already in use")


@pytest.fixture
def timed_hub() -> Iterator[str]:
    """A hub whose buses "slow" (10 kbit/s), "classic" (500 kbit/s) and "fd" (500 kbit/s,
    data phase 2 Mbit/s) are timed segments; its ``HOST:PORT``."""
    server = Hub("127.0.0.1", 0, {"slow": TimedSpec(10_000), "classic": TimedSpec(500_000),
                                  "fd": TimedSpec(500_000, 2_000_000)})
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    yield server.where
    server.close()
    thread.join(5)


def test_a_timed_bus_on_the_hub_takes_the_wire_time_and_arbitrates(timed_hub: str) -> None:
    from canconsensus.network.wire import frame_bits_for_message

    a, b = _bus(timed_hub, "slow"), _bus(timed_hub, "slow")
    try:
        first = can.Message(arbitration_id=0x300, data=bytes(8), is_extended_id=False)
        wire = frame_bits_for_message(first) / 10_000  # about 13 ms
        sent = time.time()
        a.send(first)
        time.sleep(wire / 4)  # on the wire now: the next two wait and arbitrate
        for aid in (0x200, 0x100):
            a.send(can.Message(arbitration_id=aid, data=bytes(8), is_extended_id=False))
        got = [b.recv(2.0) for _ in range(3)]
        assert all(m is not None for m in got)
        assert [m.arbitration_id for m in got] == [0x300, 0x100, 0x200]  # type: ignore[union-attr]
        ends = [m.timestamp for m in got]  # type: ignore[union-attr]
        assert ends[0] >= sent + wire * 0.999
        # back to back: each ends one frame time after the one before
        assert ends[1] - ends[0] == pytest.approx(wire, abs=1e-6)  # float time.time()
        assert ends[2] - ends[1] == pytest.approx(wire, abs=1e-6)  # float time.time()
        assert time.time() >= ends[2]  # none came before its end
        assert b.recv(0.05) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_a_timed_fd_segment_on_the_hub_carries_fd_frames(timed_hub: str) -> None:
    a = _bus(timed_hub, "fd", fd=True, receive_own_messages=True)
    b = _bus(timed_hub, "fd", fd=True, can_filters=[{"can_id": 0x123, "can_mask": 0x7FF}])
    try:
        fd = can.Message(arbitration_id=0x123, data=bytes(range(48)), is_fd=True,
                         bitrate_switch=True, is_extended_id=False)
        a.send(can.Message(arbitration_id=0x124, data=b"x", is_extended_id=False))  # filtered
        a.send(fd)
        got = _drain(b)
        assert len(got) == 1
        assert got[0].equals(fd, timestamp_delta=None, check_channel=False,
                             check_direction=False)
        echoes = _drain(a)
        assert [m.arbitration_id for m in echoes] == [0x124, 0x123]
        assert not any(m.is_rx for m in echoes)
    finally:
        a.shutdown()
        b.shutdown()


def test_an_fd_frame_on_a_classic_timed_segment_is_refused_and_said_once(
    timed_hub: str, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = _bus(timed_hub, "classic"), _bus(timed_hub, "classic")
    try:
        fd = can.Message(arbitration_id=0x10, data=bytes(12), is_fd=True, is_extended_id=False)
        a.send(fd)
        a.send(fd)
        a.send(can.Message(arbitration_id=0x11, data=b"ok", is_extended_id=False))
        assert [m.arbitration_id for m in _drain(b)] == [0x11]
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1
        assert err[0].startswith("hub: bus 'classic' refused a frame: ")
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize(("text", "why"), [
    ("seg", "expected NAME=BITRATE"),
    ("=500000", "expected NAME=BITRATE"),
    ("seg=fast", "expected NAME=BITRATE"),
    ("seg=500000/", "expected NAME=BITRATE"),
    ("seg=0", "must be positive"),
])
def test_a_bad_timed_bus_is_one_line(text: str, why: str,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match=why):
        parse_timed(text)
    with pytest.raises(SystemExit) as exit_info:
        hub_server.main(["--timed", text])
    assert exit_info.value.code == 2
    assert why in capsys.readouterr().err


@pytest.mark.slow
def test_the_hub_command_makes_a_timed_bus_and_refuses_a_bad_one() -> None:
    bad = subprocess.run([sys.executable, "-m", "canconsensus", "hub", "--timed", "seg=fast"],
                         capture_output=True, text=True, timeout=60, check=False)
    assert bad.returncode == 1
    assert bad.stderr.strip() == ("canconsensus hub: error: --timed 'seg=fast': expected "
                                  "NAME=BITRATE[/DATA_BITRATE], e.g. canconsensus=500000 or "
                                  "canconsensus=500000/2000000")
    with _hub_command("--timed", "seg=10000") as proc:
        assert proc.stderr is not None
        where = proc.stderr.readline().split()[3].rstrip(";")
        a, b = _bus(where), _bus(where)
        sent = time.time()
        a.send(can.Message(arbitration_id=3, data=bytes(8), is_extended_id=False))
        msg = b.recv(2.0)
        assert msg is not None
        assert msg.timestamp - sent >= 0.010  # 111 bits or more at 10 kbit/s: 11 ms
        a.shutdown()
        b.shutdown()


# --- what a review of the hub found (each failed before its fix) ---------------------


@pytest.mark.slow
def test_a_bus_shut_down_right_after_a_burst_loses_none_of_it() -> None:
    """Closed with frames from the hub unread, a socket resets its connection, and what
    it sent that the hub had not read yet was lost (up to half a burst)."""
    with hub_process() as address:
        for _ in range(5):
            b, a = _bus(address), _bus(address)
            b.send(can.Message(arbitration_id=1, is_extended_id=False))  # unread by a
            time.sleep(0.02)
            for i in range(200):
                a.send(can.Message(arbitration_id=0x10, data=i.to_bytes(8, "little"),
                                   is_extended_id=False))
            a.shutdown()
            got = [int.from_bytes(m.data, "little") for m in _drain(b)]
            b.shutdown()
            assert got == list(range(200))


def test_a_frame_that_comes_with_the_hubs_answer_is_not_held_back() -> None:
    """A hub may write a peer's frame right behind its "ok": the bus has it at once."""
    from canconsensus.plugins.hub import pack_frame

    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        frame = can.Message(arbitration_id=0x321, data=b"first", is_extended_id=False)

        def answer() -> None:
            conn, _ = server.accept()
            with conn:
                conn.makefile("rb").readline()
                conn.sendall(b"ok\n" + pack_frame(frame, 1.0))
                conn.recv(100)  # until the bus closes

        thread = threading.Thread(target=answer, daemon=True)
        thread.start()
        bus = HubBus(f"127.0.0.1:{server.getsockname()[1]}/x")
        try:
            msg = bus.recv(1.0)
        finally:
            bus.shutdown()
        thread.join(5)
    assert msg is not None
    assert bytes(msg.data) == b"first"


@pytest.mark.parametrize("hello", [
    b'{"channel": "seg", "filters": ' + b"[" * 100_000 + b"]" * 100_000 + b"}\n",
    b'{"channel": "seg", "filters": [{"can_id": 1, "can_mask": Infinity}]}\n',
    b'{"channel": "seg", "filters": [{"can_id": 1.5, "can_mask": 2047}]}\n',
    b'{"channel": "slow", "filters": [{"can_id": "1", "can_mask": 2047}]}\n',
    b'{"channel": "slow", "filters": [{"can_id": 1, "can_mask": 2047, "extended": 1}]}\n',
    b'{"channel": "seg", "fd": "yes"}\n',
    b'["seg"]\n',
], ids=["nested", "infinity", "float-id", "string-id-timed", "int-extended", "fd-string",
        "not-an-object"])
@pytest.mark.slow
def test_a_hostile_hello_is_refused_and_the_hub_goes_on(timed_hub: str, hello: bytes) -> None:
    a, b = _bus(timed_hub, "slow"), _bus(timed_hub)
    try:
        with _raw(timed_hub) as s:
            s.sendall(hello)
            reply = s.makefile("rb").read()
        assert reply.startswith(b"error: bad hello ("), reply
        c, d = _bus(timed_hub), _bus(timed_hub, "slow")
        c.send(can.Message(arbitration_id=7, is_extended_id=False))
        d.send(can.Message(arbitration_id=8, is_extended_id=False))
        assert [m.arbitration_id for m in _drain(b)] == [7]
        assert [m.arbitration_id for m in _drain(a)] == [8]
        c.shutdown()
        d.shutdown()
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("body", [
    b"[" * 100_000 + b"]" * 100_000,
    b'[{"can_id": 1, "can_mask": -Infinity}]',
    b'[{"can_id": 1.0, "can_mask": 2047}]',
    b'{"can_id": 1}',
])
@pytest.mark.slow
def test_hostile_filters_close_only_their_client(
    timed_hub: str, body: bytes, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = _bus(timed_hub, "slow"), _bus(timed_hub, "slow")
    try:
        with _raw(timed_hub) as s:
            s.sendall(b'{"channel": "slow"}\n')
            assert s.recv(3) == b"ok\n"
            s.sendall(HEADER.pack(2, 0.0, len(body), 0, 0, 0) + body)
            assert s.makefile("rb").read() == b""  # closed by the hub
        assert "bad filters" in capsys.readouterr().err
        a.send(can.Message(arbitration_id=9, is_extended_id=False))
        assert [m.arbitration_id for m in _drain(b)] == [9]
    finally:
        a.shutdown()
        b.shutdown()


def test_bad_filters_are_refused_by_the_bus_itself(hub: str) -> None:
    with pytest.raises(can.CanInitializationError, match="can_id must be an integer"):
        _bus(hub, can_filters=[{"can_id": "16", "can_mask": 0x7FF}])
    bus = _bus(hub)
    try:
        with pytest.raises(TypeError, match="a filter must be a dict"):
            bus.set_filters([0x10])  # type: ignore[list-item]
    finally:
        bus.shutdown()


def test_frames_sent_before_new_filters_took_effect_meet_the_new_filters(hub: str) -> None:
    """As on python-can's virtual bus: recv never returns a frame the filters in force
    reject, also one the hub sent under the old filters."""
    a, b = _bus(hub), _bus(hub)
    try:
        a.send(can.Message(arbitration_id=0x100, data=b"old", is_extended_id=False))
        time.sleep(0.2)  # in b's socket, unread
        b.set_filters([{"can_id": 0x200, "can_mask": 0x7FF}])
        time.sleep(0.2)  # the hub's marker right behind it: one read takes both
        a.send(can.Message(arbitration_id=0x100, data=b"new", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x200, data=b"want", is_extended_id=False))
        assert [bytes(m.data) for m in _drain(b)] == [b"want"]
    finally:
        a.shutdown()
        b.shutdown()


def test_the_hubs_stderr_goes_to_a_file_not_a_pipe(tmp_path: Path) -> None:
    """A pipe nobody read stopped the hub once it was full (about 400 lines)."""
    log = tmp_path / "hub.txt"
    with hub_process(timed={"c": TimedSpec(500_000)}, log=log) as address:
        for _ in range(3):
            a = _bus(address, "c")
            a.send(can.Message(arbitration_id=1, data=bytes(12), is_fd=True,
                               is_extended_id=False))
            a.shutdown()
    lines = log.read_text().splitlines()
    assert len(lines) == 3
    assert all(line.startswith("hub: bus 'c' refused a frame: its bus was opened without "
                               "fd=True") for line in lines)


@pytest.mark.slow
def test_the_hub_takes_so_many_clients_and_drops_a_silent_connection(
    monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(hub_server, "MAX_CLIENTS", 3)
    monkeypatch.setattr(hub_server, "HELLO_WAIT", 0.3)
    server = Hub("127.0.0.1", 0)
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    silent = _raw(server.where)
    buses = [_bus(server.where), _bus(server.where)]
    try:
        with pytest.raises(can.CanInitializationError, match="the hub has 3 clients"):
            _bus(server.where)
        silent.settimeout(5)
        assert silent.recv(100) == b""  # no hello in time: closed
        buses.append(_bus(server.where))  # its place is free again
        buses[0].send(can.Message(arbitration_id=4, is_extended_id=False))
        assert [m.arbitration_id for m in _drain(buses[2])] == [4]
    finally:
        silent.close()
        for bus in buses:
            bus.shutdown()
        server.close()
        thread.join(5)


@pytest.mark.parametrize(("name", "kwargs", "why"), [
    ("classic", {"fd": True}, "bus 'classic' is classic CAN: cannot join it with fd=True"),
    ("classic", {"bitrate": 250_000},
     "bus 'classic' runs at 500000 bit/s; cannot join it at 250000 bit/s"),
    ("fd", {"fd": True, "data_bitrate": 1_000_000},
     "bus 'fd' has its data phase at 2000000 bit/s; cannot join it at 1000000 bit/s"),
])
def test_a_timed_bus_on_the_hub_refuses_a_join_it_does_not_match(
    timed_hub: str, name: str, kwargs: dict[str, object], why: str
) -> None:
    with pytest.raises(can.CanInitializationError, match=why):
        _bus(timed_hub, name, **kwargs)


def test_a_classic_client_on_a_timed_fd_bus_cannot_send_fd_frames(
    timed_hub: str, capsys: pytest.CaptureFixture[str]
) -> None:
    a = _bus(timed_hub, "fd", bitrate=500_000)  # classic frames only
    b = _bus(timed_hub, "fd", fd=True)
    try:
        a.send(can.Message(arbitration_id=1, data=bytes(12), is_fd=True, is_extended_id=False))
        a.send(can.Message(arbitration_id=2, data=bytes(8), is_extended_id=False))
        assert [m.arbitration_id for m in _drain(b)] == [2]
        assert "was opened without fd=True" in capsys.readouterr().err
    finally:
        a.shutdown()
        b.shutdown()


def test_a_hub_closed_without_serving_closes_its_socket() -> None:
    server = Hub("127.0.0.1", 0)
    server.close()
    assert server._listener.fileno() == -1


def test_recv_after_shutdown_is_a_can_error(hub: str) -> None:
    bus = _bus(hub)
    bus.shutdown()
    with pytest.raises(can.CanOperationError, match="shut down"):
        bus.recv(0)


def test_a_port_out_of_range_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        hub_server.main(["--port", "70000"])
    assert exit_info.value.code == 2
    assert "--port 70000: not 0 to 65535" in capsys.readouterr().err


def test_a_sender_cannot_pass_its_frame_off_as_the_receivers_own(hub: str) -> None:
    b = _bus(hub)
    try:
        with _raw(hub) as s:
            s.sendall(b'{"channel": "seg"}\n')
            assert s.recv(3) == b"ok\n"
            s.sendall(HEADER.pack(1, 0.0, 5, 0x40 | 0x80, 0, 0))  # ECHO and an unknown bit
            got = _drain(b)
        assert len(got) == 1
        assert got[0].is_rx
    finally:
        b.shutdown()


def test_a_timed_bus_that_leaves_still_sends_what_it_had_queued(timed_hub: str) -> None:
    """A node's last frame, queued on a timed segment just before it shut its bus down,
    goes out as a controller's would (the hub shut the client's bus down at once, which
    dropped it: a plant's closing SYNC was lost so, and every other node waited)."""
    a, b = _bus(timed_hub, "slow"), _bus(timed_hub, "slow")
    try:
        for aid in (0x10, 0x11, 0x12):  # about 13 ms each at 10 kbit/s
            a.send(can.Message(arbitration_id=aid, data=bytes(8), is_extended_id=False))
        a.shutdown()
        assert [m.arbitration_id for m in [b.recv(2.0) for _ in range(3)] if m] == [
            0x10, 0x11, 0x12]
    finally:
        a.shutdown()
        b.shutdown()


def test_a_hub_that_never_confirms_new_filters_is_one_error() -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()

        def answer() -> None:
            conn, _ = server.accept()
            with conn:
                conn.makefile("rb").readline()
                conn.sendall(b"ok\n")
                while conn.recv(100):  # reads the filters, never confirms them
                    pass

        thread = threading.Thread(target=answer, daemon=True)
        thread.start()
        bus = HubBus(f"127.0.0.1:{server.getsockname()[1]}/x", timeout=0.2)
        try:
            with pytest.raises(can.CanOperationError, match="did not confirm the new filters"):
                bus.set_filters([{"can_id": 1, "can_mask": 0x7FF}])
        finally:
            bus.shutdown()
        thread.join(5)


_SIGTERM_WHILE_DROPPING = """
import linecache, os, signal, sys
from canconsensus.plugins import hub_server

code = hub_server.Hub._drop.__code__
sent = []

def lines(frame, event, arg):
    line = linecache.getline(code.co_filename, frame.f_lineno)
    if event == "line" and "_timed_clients.remove" in line and not sent:
        sent.append(1)
        os.kill(os.getpid(), signal.SIGTERM)  # lands in the middle of the drop
    return lines

def calls(frame, event, arg):
    return lines if frame.f_code is code else None

sys.settrace(calls)
sys.exit(hub_server.main(["--timed", "c=500000"]))
"""


def test_a_sigterm_while_a_client_is_dropped_ends_the_hub_cleanly(tmp_path: Path) -> None:
    """SIGTERM used to raise SystemExit wherever the hub was: in the middle of dropping a
    timed client, that client's bus was never shut down (CI's hub.txt had python-can's
    "TimedBus was not properly shut down")."""
    err = tmp_path / "stderr.txt"
    with err.open("w") as err_file:
        proc = subprocess.Popen([sys.executable, "-c", _SIGTERM_WHILE_DROPPING],
                                stdout=subprocess.PIPE, stderr=err_file, text=True)
    try:
        assert proc.stdout is not None
        address = proc.stdout.readline().removeprefix("hub listening on ").strip()
        bus = _bus(address, "c")
        bus.send(can.Message(arbitration_id=1, is_extended_id=False))
        bus.shutdown()  # the hub drops it, and the signal comes
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        assert proc.stdout is not None
        proc.stdout.close()
    assert err.read_text() == ""


def test_a_bus_in_a_process_with_many_files_open_still_receives() -> None:
    """select() takes descriptors below 1024 only: a node with more files open waits
    with poll instead (the hub, in a process of its own, keeps its select())."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and hard < 1200:
        pytest.skip(f"this process may open {hard} files only")
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, 1200), hard))
    with contextlib.ExitStack() as stack:
        hub = stack.enter_context(hub_process())
        stack.callback(resource.setrlimit, resource.RLIMIT_NOFILE, (soft, hard))
        resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, 1200), hard))
        spares = [stack.enter_context(socket.socket()) for _ in range(1100)]
        assert spares[-1].fileno() >= 1024
        a = _bus(hub)
        b = _bus(hub)
        try:
            assert b._sock.fileno() >= 1024
            a.send(can.Message(arbitration_id=5, data=b"far", is_extended_id=False))
            msg = b.recv(2.0)
            assert msg is not None
            assert bytes(msg.data) == b"far"
            assert b.recv(0.05) is None
            b.set_filters([{"can_id": 6, "can_mask": 0x7FF}])
        finally:
            a.shutdown()
            b.shutdown()


def test_a_hub_out_of_descriptors_for_select_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    server = Hub("127.0.0.1", 0)
    monkeypatch.setattr(hub_server, "MAX_FD", 0)  # every new descriptor is too high
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    try:
        with pytest.raises(can.CanInitializationError,
                           match="the hub's process has 0 files open, as many as its select"):
            _bus(server.where)
    finally:
        server.close()
        thread.join(5)
