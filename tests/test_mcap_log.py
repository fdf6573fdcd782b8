"""Tests of the MCAP python-can writer/reader plugin (:mod:`canconsensus.plugins.mcap_log`)."""

from __future__ import annotations

import functools
import io
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from cantools.database.can import Database, Message, Signal
from cantools.database.conversion import BaseConversion
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader

from canconsensus.plugins.mcap_log import (
    DBC_MEDIA_TYPE,
    DEFAULT_DBC_ATTACHMENT,
    FRAME_SCHEMA_NAME,
    McapReader,
    McapWriter,
    frame_from_json,
    frame_to_json,
    read_attachments,
    read_metadata,
)

INTEROP_DIR = Path(__file__).parent / "mcap_interop"


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def make_frames(n: int, seed: int = 1, t0: float = 1_700_000_000.123456) -> list[can.Message]:
    """Deterministic mix of standard/extended ids, all classic DLCs, odd timestamps."""
    rng = random.Random(seed)
    frames = []
    for i in range(n):
        extended = i % 3 == 0
        arb_id = rng.randrange(0x2000_0000 if extended else 0x800)
        dlc = i % 9
        frames.append(
            can.Message(
                timestamp=t0 + i * 0.000_987_654_3 + rng.random() * 1e-6,
                arbitration_id=arb_id,
                is_extended_id=extended,
                data=bytes(rng.randrange(256) for _ in range(dlc)),
                channel="vcan0" if i % 2 else None,
            )
        )
    return frames


def write_frames(path: Path, frames: list[can.Message], **kwargs: Any) -> None:
    with McapWriter(path, **kwargs) as writer:
        for frame in frames:
            writer.on_message_received(frame)


def read_frames(source: Path | bytes, **kwargs: Any) -> tuple[list[can.Message], str | None]:
    """All frames of a file (or of raw bytes) plus the reader's ``damaged`` note."""
    file = io.BytesIO(source) if isinstance(source, bytes) else source
    with McapReader(file, **kwargs) as reader:
        frames = list(reader)
        return frames, reader.damaged


def stock_messages(path: Path, topic: str) -> list[tuple[Any, Any, Any]]:
    """(schema, channel, message) of one topic, read with the stock seeking mcap reader."""
    with path.open("rb") as fh:
        return list(make_reader(fh).iter_messages(topics=[topic], log_time_order=False))


def assert_same_frame(got: can.Message, want: can.Message) -> None:
    assert got.arbitration_id == want.arbitration_id
    assert got.is_extended_id == want.is_extended_id
    assert got.dlc == want.dlc
    assert bytes(got.data) == bytes(want.data)
    assert got.timestamp == want.timestamp


@pytest.fixture
def database() -> Database:
    """A one-message database: Gwcf (0x123) with an unsigned scaled and a signed signal."""
    message = Message(
        frame_id=0x123,
        name="Gwcf",
        length=4,
        signals=[
            Signal(
                "Speed",
                start=0,
                length=16,
                conversion=BaseConversion.factory(scale=0.5, offset=-10),
                unit="m/s",
            ),
            Signal("Mode", start=16, length=8, is_signed=True),
        ],
    )
    return Database(messages=[message])


# --------------------------------------------------------------------------------------
# writer / reader basics
# --------------------------------------------------------------------------------------


def test_logger_entry_point_returns_mcap_writer(tmp_path: Path) -> None:
    writer = can.Logger(str(tmp_path / "x.mcap"))
    try:
        assert isinstance(writer, McapWriter)
    finally:
        writer.stop()
    reader = can.LogReader(str(tmp_path / "x.mcap"))
    assert isinstance(reader, McapReader)
    with reader:
        assert list(reader) == []
        assert reader.damaged is None


def test_round_trip_1000_frames_via_logger_and_log_reader(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    frames = make_frames(1000)
    with can.Logger(str(path)) as writer:
        for frame in frames:
            writer.on_message_received(frame)

    with can.LogReader(str(path)) as reader:
        got = list(reader)
        assert reader.damaged is None
    assert len(got) == len(frames)
    for g, w in zip(got, frames, strict=True):
        assert_same_frame(g, w)
        assert g.channel == w.channel
        assert not g.is_remote_frame
        assert not g.is_error_frame

    # log_time / publish_time are integer nanoseconds of msg.timestamp
    stock = stock_messages(path, "/can/frames")
    assert [round(f.timestamp * 1e9) for f in frames] == [m.log_time for _, _, m in stock]
    assert all(m.publish_time == m.log_time for _, _, m in stock)


def test_frame_channel_schema_and_json(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    frame = can.Message(
        timestamp=12.5, arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\x01\x02\x03"
    )
    write_frames(path, [frame])
    [(schema, channel, message)] = stock_messages(path, "/can/frames")
    assert schema.name == FRAME_SCHEMA_NAME
    assert schema.encoding == "jsonschema"
    assert channel.message_encoding == "json"
    json_schema = json.loads(schema.data)
    assert {"id", "is_extended", "is_error", "is_rtr", "dlc", "data", "channel"} <= set(
        json_schema["properties"]
    )
    body = json.loads(message.data)
    assert body["id"] == 0x1ABCDEF0
    assert body["is_extended"] is True
    assert body["is_error"] is False
    assert body["is_rtr"] is False
    assert body["dlc"] == 3
    assert body["data"] == [1, 2, 3, 0, 0, 0, 0, 0]
    assert body["channel"] == ""
    assert message.log_time == 12_500_000_000


def test_special_frames_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    frames = [
        can.Message(timestamp=1.0, arbitration_id=0x10, is_remote_frame=True, dlc=4),
        can.Message(timestamp=2.0, arbitration_id=0x0, is_error_frame=True, data=b"\x20" * 8),
        can.Message(
            timestamp=3.0,
            arbitration_id=0x7FF,
            is_fd=True,
            bitrate_switch=True,
            data=bytes(range(64)),
        ),
        can.Message(timestamp=4.0, arbitration_id=0x11, data=b"\xff", is_rx=False, channel=3),
    ]
    write_frames(path, frames, topic_prefix="robot/can0")
    assert [c.topic for _, c, _ in stock_messages(path, "/robot/can0/frames")] == [
        "/robot/can0/frames"
    ] * 4
    got, damaged = read_frames(path)
    assert damaged is None
    assert len(got) == 4
    for g, w in zip(got, frames, strict=True):
        assert_same_frame(g, w)
        assert g.is_remote_frame == w.is_remote_frame
        assert g.is_error_frame == w.is_error_frame
        assert g.is_fd == w.is_fd
        assert g.bitrate_switch == w.bitrate_switch
        assert g.is_rx == w.is_rx
    assert got[3].channel == "3"


def test_frame_json_helpers_round_trip() -> None:
    msg = can.Message(timestamp=0.1 + 0.2, arbitration_id=0x42, data=b"\x05\x06", channel="c")
    obj = frame_to_json(msg)
    assert len(obj["data"]) == 8
    back = frame_from_json(json.loads(json.dumps(obj)))
    assert back.equals(msg, timestamp_delta=0.0)


def test_stop_is_idempotent_and_late_messages_are_dropped(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    writer = McapWriter(path)
    writer.on_message_received(can.Message(arbitration_id=1))
    writer.stop()
    writer.stop()
    writer.on_message_received(can.Message(arbitration_id=2))
    assert writer.file.closed
    assert [m.arbitration_id for m in read_frames(path)[0]] == [1]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"append": True},
        {"compression": "brotli"},
        {"dbc_text": 'VERSION ""\n', "dbc_path": "x.dbc"},
    ],
)
def test_invalid_arguments_fail_before_creating_the_file(
    tmp_path: Path, kwargs: dict[str, Any]
) -> None:
    path = tmp_path / "x.mcap"
    with pytest.raises(ValueError, match=r"append|compression|at most one"):
        McapWriter(path, **kwargs)
    assert not path.exists()


def test_reader_topic_selection(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    write_frames(path, make_frames(10), topic_prefix="/a")
    assert len(read_frames(path, topic="/a/frames")[0]) == 10
    assert read_frames(path, topic="/b/frames")[0] == []


# --------------------------------------------------------------------------------------
# decoded channels, attachments, metadata
# --------------------------------------------------------------------------------------


def test_decoded_channels(tmp_path: Path, database: Database) -> None:
    path = tmp_path / "x.mcap"
    gwcf = database.get_message_by_name("Gwcf")
    good = [
        can.Message(
            timestamp=10.0 + i,
            arbitration_id=0x123,
            is_extended_id=False,
            data=gwcf.encode({"Speed": 0.5 * i - 10, "Mode": i - 3}),
        )
        for i in range(6)
    ]
    frames = [
        good[0],
        can.Message(
            timestamp=20.0, arbitration_id=0x123, is_extended_id=False, data=b"\x01"
        ),  # too short
        can.Message(
            timestamp=21.0, arbitration_id=0x124, is_extended_id=False, data=b"\x00" * 4
        ),  # not in DBC
        can.Message(  # right id, wrong frame format
            timestamp=22.0, arbitration_id=0x123, is_extended_id=True, data=b"\x00" * 4
        ),
        can.Message(
            timestamp=23.0, arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=4
        ),
        *good[1:],
    ]
    write_frames(path, frames, database=database)

    decoded = stock_messages(path, "/can/decoded/Gwcf")
    assert len(decoded) == len(good)
    schema = decoded[0][0]
    assert schema.encoding == "jsonschema"
    assert set(json.loads(schema.data)["properties"]) == {"Speed", "Mode"}
    assert decoded[0][1].message_encoding == "json"
    for i, (_, _, message) in enumerate(decoded):
        assert json.loads(message.data) == {"Speed": 0.5 * i - 10, "Mode": i - 3}
        assert message.log_time == round(good[i].timestamp * 1e9)
    # every frame, decodable or not, is on the raw channel
    assert len(stock_messages(path, "/can/frames")) == len(frames)
    assert len(read_frames(path)[0]) == len(frames)

    # the database is attached as DBC text, so a replay can recover it
    attachments = read_attachments(path)
    assert set(attachments) == {DEFAULT_DBC_ATTACHMENT}
    recovered = cantools.database.load_string(attachments[DEFAULT_DBC_ATTACHMENT].decode(), "dbc")
    assert recovered.get_message_by_frame_id(0x123).name == "Gwcf"


def test_dbc_path_and_text_are_attached(tmp_path: Path, database: Database) -> None:
    dbc = tmp_path / "gwcf.dbc"
    dbc.write_text(database.as_dbc_string(), encoding="utf-8")
    frame = can.Message(
        timestamp=1.0, arbitration_id=0x123, is_extended_id=False, data=b"\x14\x00\x02\x00"
    )

    by_path = tmp_path / "path.mcap"
    write_frames(by_path, [frame], dbc_path=dbc)
    by_text = tmp_path / "text.mcap"
    write_frames(by_text, [frame], dbc_text=dbc.read_text(encoding="utf-8"))

    assert read_attachments(by_path) == {"gwcf.dbc": dbc.read_bytes()}
    text = dbc.read_text(encoding="utf-8").encode("utf-8")  # universal newlines
    assert read_attachments(by_text) == {DEFAULT_DBC_ATTACHMENT: text}
    for path in (by_path, by_text):
        [(_, _, message)] = stock_messages(path, "/can/decoded/Gwcf")
        assert json.loads(message.data) == {"Speed": 0.0, "Mode": 2}
        with path.open("rb") as fh:
            [attachment] = make_reader(fh).iter_attachments()
        assert attachment.media_type == DBC_MEDIA_TYPE


def test_attachments_and_metadata_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    attachments = {"scenario.toml": "[run]\nseed = 3\n", "blob.bin": bytes(range(256))}
    metadata = {"run": {"seed": "3", "scenario": "ring4"}, "host": {"python": sys.version}}
    write_frames(path, make_frames(50), attachments=attachments, metadata=metadata)

    assert read_attachments(path) == {
        "scenario.toml": b"[run]\nseed = 3\n",
        "blob.bin": bytes(range(256)),
    }
    assert read_metadata(path) == metadata
    with path.open("rb") as fh:
        media = {a.name: a.media_type for a in make_reader(fh).iter_attachments()}
    assert media == {"scenario.toml": "text/plain", "blob.bin": "application/octet-stream"}


def test_attachments_and_metadata_survive_truncation(tmp_path: Path, database: Database) -> None:
    path = tmp_path / "x.mcap"
    metadata = {"run": {"seed": "3"}}
    write_frames(
        path,
        make_frames(3000),
        database=database,
        attachments={"scenario.toml": "x = 1\n"},
        metadata=metadata,
        chunk_size=8 * 1024,
    )
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    assert set(read_attachments(cut)) == {"scenario.toml", DEFAULT_DBC_ATTACHMENT}
    assert read_metadata(cut) == metadata
    # a file cut inside the header has nothing, but does not raise
    cut.write_bytes(data[:12])
    assert read_attachments(cut) == {}
    assert read_metadata(cut) == {}


# --------------------------------------------------------------------------------------
# chunking and crash safety
# --------------------------------------------------------------------------------------


def test_chunk_size_is_capped(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    write_frames(path, make_frames(2000), chunk_size=16 * 1024, flush_interval=None)
    with path.open("rb") as fh:
        chunks = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) > 5
    assert {c.compression for c in chunks} == {"zstd"}
    # a chunk closes as soon as it exceeds chunk_size, so it overshoots by < one record
    assert max(c.uncompressed_size for c in chunks) < 16 * 1024 + 1024


def test_time_based_flush_on_message(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    frames = make_frames(501)
    now = [100.0]  # a clock stepped by hand: no waiting on the wall clock
    with McapWriter(path, flush_interval=0.2, background_flush=False,
                    clock=lambda: now[0]) as writer:
        for frame in frames[:500]:
            writer.on_message_received(frame)
        now[0] += 0.19
        writer.on_message_received(frames[499])  # within flush_interval: nothing flushed
        assert read_frames(path.read_bytes())[0] == []  # still in the open chunk
        now[0] += 0.06
        writer.on_message_received(frames[500])  # > flush_interval: closes the chunk
        got, damaged = read_frames(path.read_bytes())
        assert len(got) == 502
        assert damaged is not None
    assert len(read_frames(path)[0]) == 502


def test_background_flush_while_bus_is_idle(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    with McapWriter(path, flush_interval=0.2) as writer:
        for frame in make_frames(300):
            writer.on_message_received(frame)
        deadline = time.monotonic() + 5.0
        got: list[can.Message] = []
        while time.monotonic() < deadline and len(got) < 300:
            time.sleep(0.05)
            got = read_frames(path.read_bytes())[0]
        assert len(got) == 300


CRASH_CHILD = """
import sys, time
from pathlib import Path
import can
from canconsensus.plugins.mcap_log import McapWriter

path, flag, more = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
writer = McapWriter(path, attachments={"scenario.toml": "crash = true\\n"})

def frame(i):
    return can.Message(timestamp=1000.0 + i * 1e-3, arbitration_id=i % 0x800,
                       data=i.to_bytes(4, "little"))

for i in range(2000):
    writer.on_message_received(frame(i))
start = time.monotonic()
time.sleep(1.3)  # no traffic: only the time-based flush can save these 2000 frames
flag.write_text(f"{time.monotonic() - start:.3f}")
i = 2000
while True:  # keep writing until SIGKILLed
    writer.on_message_received(frame(i))
    i += 1
    if i == 2200:  # frames in an open chunk: the parent may kill now
        more.write_text("200")
    time.sleep(0.0002)
"""


@pytest.mark.slow
def test_sigkill_keeps_frames_flushed_before_the_crash(tmp_path: Path) -> None:
    path = tmp_path / "crash.mcap"
    flag = tmp_path / "elapsed.txt"
    more = tmp_path / "more.txt"
    with (tmp_path / "stderr.txt").open("wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", CRASH_CHILD, str(path), str(flag), str(more)],
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
        try:
            deadline = time.monotonic() + 30.0
            while not flag.exists() or not flag.read_text():
                if proc.poll() is not None or time.monotonic() > deadline:
                    pytest.fail(
                        f"writer child ended early: {(tmp_path / 'stderr.txt').read_text()}"
                    )
                time.sleep(0.02)
            assert float(flag.read_text()) >= 1.2
            while not more.exists() or not more.read_text():  # frames into an open chunk
                if proc.poll() is not None or time.monotonic() > deadline:
                    pytest.fail(
                        f"writer child ended early: {(tmp_path / 'stderr.txt').read_text()}"
                    )
                time.sleep(0.005)
            os.kill(proc.pid, signal.SIGKILL)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL

    got, damaged = read_frames(path)
    assert damaged is not None
    assert "truncated" in damaged
    assert len(got) >= 2000
    for i, msg in enumerate(got):
        assert msg.arbitration_id == i % 0x800
        assert bytes(msg.data) == i.to_bytes(4, "little")
        assert msg.timestamp == 1000.0 + i * 1e-3
    assert read_attachments(path) == {"scenario.toml": b"crash = true\n"}


def _read_with_timeout(data: bytes, timeout: float = 10.0) -> tuple[list[can.Message], str | None]:
    """Read frames from ``data`` in a helper thread; fail instead of hanging forever."""
    result: dict[str, Any] = {}

    def run() -> None:
        try:
            result["value"] = read_frames(data)
        except BaseException as exc:
            result["error"] = exc

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(timeout)
    assert not worker.is_alive(), f"reader hung on {len(data)} bytes"
    if "error" in result:
        raise result["error"]
    return result["value"]


@pytest.mark.slow
def test_truncated_files_never_hang_or_raise(tmp_path: Path, database: Database) -> None:
    path = tmp_path / "x.mcap"
    frames = make_frames(3000)
    write_frames(
        path,
        frames,
        database=database,
        attachments={"a.txt": "a"},
        metadata={"m": {"k": "v"}},
        chunk_size=8 * 1024,
    )
    data = path.read_bytes()
    offsets = sorted(
        {0, 1, 7, 8, 9, 16, 17, 100, len(data) - 1, len(data) - 8, len(data) - 9}
        | set(range(0, len(data), max(1, len(data) // 60)))
    )
    previous = 0
    cut = tmp_path / "cut.mcap"
    for offset in offsets:
        cut.write_bytes(data[:offset])
        got, damaged = read_frames(cut)
        assert damaged is not None, offset
        assert len(got) >= previous  # more bytes never means fewer frames
        previous = len(got)
        for g, w in zip(got, frames, strict=False):
            assert_same_frame(g, w)
        read_attachments(cut)
        read_metadata(cut)
    assert previous > 2000  # only the tail (last chunk + summary) is lost near the end
    got, damaged = read_frames(path)
    assert damaged is None
    assert len(got) == 3000


@functools.cache
def _unfinished_file() -> bytes:
    """Bytes of a 400-frame recording whose chunks are flushed but which has no footer."""
    buf = io.BytesIO()
    with McapWriter(buf, chunk_size=2048, flush_interval=None) as writer:
        for frame in make_frames(400):
            writer.on_message_received(frame)
        writer.flush()
        return buf.getvalue()  # before stop() writes the summary (and closes buf)


#: Where a file is cut (its share kept), and which bytes are flipped (where, by what XOR).
CUTS = st.floats(min_value=0.0, max_value=1.0)
FLIPS = st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(1, 255)), max_size=3)


def _damaged(original: bytes, cut: float, flips: list[tuple[float, int]]) -> bytes:
    """``original`` with ``flips`` applied, then cut to its ``cut`` share."""
    data = bytearray(original)
    for where, xor in flips:
        data[min(len(data) - 1, int(where * len(data)))] ^= xor
    return bytes(data[: int(cut * len(data))])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cut=CUTS, flips=FLIPS)
def test_damaged_bytes_never_raise_from_iteration(
    cut: float, flips: list[tuple[float, int]]
) -> None:
    got, damaged = _read_with_timeout(_damaged(_unfinished_file(), cut, flips))
    assert damaged is not None  # never complete: no footer
    assert len(got) <= 400


@functools.cache
def _finished_file() -> bytes:
    """Bytes of a finished 600-frame recording with decoded channels, in small chunks."""
    buf = io.BytesIO()
    message = Message(frame_id=0x123, name="Gwcf", length=4, signals=[
        Signal("Speed", start=0, length=16), Signal("Mode", start=16, length=8)])
    writer = McapWriter(buf, database=Database(messages=[message]), chunk_size=4096,
                        flush_interval=None)
    for i, frame in enumerate(make_frames(600, seed=9)):
        if i % 3 == 0:
            frame.arbitration_id, frame.is_extended_id, frame.dlc = 0x123, False, 4
            frame.data = bytearray(bytes([i % 256, 1, 2, 3]))
        writer.on_message_received(frame)
    writer._writer.finish()  # the summary, without closing buf
    return buf.getvalue()


def _frames_both_ways(data: bytes) -> tuple[list[tuple[Any, ...]], ...]:
    """Each frame's fields and the damage (None or not) as our reader reads ``data``, then
    as it reads it through mcap's own stream and chunk readers."""
    out = []
    for fast in (True, False):
        reader = McapReader(io.BytesIO(data))
        reader._fast_records = fast
        frames = [(m.timestamp, m.arbitration_id, m.is_extended_id, m.dlc, bytes(m.data),
                   m.channel) for m in reader]
        out.append([*frames, ("damaged", reader.damaged is not None, reader.frames_skipped)])
    return out[0], out[1]


@pytest.mark.slow
def test_the_fast_readers_read_what_mcaps_readers_read() -> None:
    """Whole, and cut anywhere: the same frames and the same damage, record for record."""
    data = _finished_file()
    fast, stock = _frames_both_ways(data)
    assert fast == stock
    assert fast[-1] == ("damaged", False, 0)
    assert len(fast) == 601
    for cut in range(0, len(data), max(1, len(data) // 97)):
        fast, stock = _frames_both_ways(data[:cut])
        assert fast == stock, cut


def test_an_mcap_without_the_private_parts_is_read_by_its_own_readers(
    monkeypatch: pytest.MonkeyPatch
) -> None:
    """Where the faster readers cannot plug in (no mcap_chunks: an mcap without its
    private modules), mcap's own readers read the same frames."""
    data = _finished_file()
    want = _frames_both_ways(data)[1]
    with monkeypatch.context() as patch:
        patch.setitem(sys.modules, "canconsensus.plugins.mcap_chunks", None)  # ImportError
        assert _frames_both_ways(data)[0] == want


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cut=CUTS, flips=FLIPS)
def test_on_damaged_bytes_the_fast_readers_lose_no_frame_mcaps_readers_read(
    cut: float, flips: list[tuple[float, int]]
) -> None:
    """Every frame mcap's readers give of damaged bytes, ours give too, in the same order.
    Ours may give more: a damaged message index, which they skip whole, throws mcap's off
    the records after it."""
    fast, stock = _frames_both_ways(_damaged(_finished_file(), cut, flips))
    assert fast[:len(stock) - 1] == stock[:-1]
    if not flips:
        assert fast == stock


# --------------------------------------------------------------------------------------
# interoperability with the reference TypeScript implementation
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def node_counter() -> list[str]:
    """Command prefix running ``tests/mcap_interop/count.mjs`` (installs @mcap/* if needed)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node/npm not installed: cannot cross-check with @mcap/core")
    if not (INTEROP_DIR / "node_modules" / "@mcap" / "support").is_dir():
        try:
            proc = subprocess.run(
                [npm, "install", "--no-audit", "--no-fund", "--ignore-scripts"],
                cwd=INTEROP_DIR,
                capture_output=True,
                text=True,
                timeout=600,
                check=False,
            )
        except (OSError, subprocess.TimeoutExpired) as exc:
            pytest.skip(f"npm install of @mcap/core/@mcap/support failed: {exc}")
        if proc.returncode != 0:
            pytest.skip(f"npm install of @mcap/core/@mcap/support failed: {proc.stderr[-500:]}")
    return [node, str(INTEROP_DIR / "count.mjs")]


@pytest.mark.slow
def test_typescript_reader_counts_match(
    tmp_path: Path, database: Database, node_counter: list[str]
) -> None:
    path = tmp_path / "x.mcap"
    frames = [f for f in make_frames(5000) if f.arbitration_id != 0x123 or f.is_extended_id]
    gwcf = database.get_message_by_name("Gwcf")
    decodable = [
        can.Message(
            timestamp=2e9 + i,
            arbitration_id=0x123,
            is_extended_id=False,
            data=gwcf.encode({"Speed": i % 50, "Mode": 1}),
        )
        for i in range(700)
    ]
    metadata = {"run": {"seed": "7"}}
    write_frames(
        path,
        frames + decodable,
        database=database,
        attachments={"scenario.toml": "seed = 7\n"},
        metadata=metadata,
        chunk_size=32 * 1024,
    )
    proc = subprocess.run(
        [*node_counter, str(path)], capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    expected = {"/can/frames": len(frames) + len(decodable), "/can/decoded/Gwcf": len(decodable)}
    assert result["indexed"] == expected
    assert result["stream"] == expected
    assert result["json_errors"] == 0
    assert result["schemas"] == {
        "/can/frames": FRAME_SCHEMA_NAME,
        "/can/decoded/Gwcf": "canconsensus/decoded/Gwcf",
    }
    assert result["attachments"] == {"scenario.toml": "text/plain", "network.dbc": DBC_MEDIA_TYPE}
    assert result["metadata"] == metadata


#: An MCAP file begins and, once closed, ends with these bytes (the MCAP spec's magic).
MCAP_MAGIC = b"\x89MCAP0\r\n"


def _ends_with_magic(path: Path) -> bool:
    with path.open("rb") as fh:
        fh.seek(0, os.SEEK_END)
        if fh.tell() < 2 * len(MCAP_MAGIC):
            return False
        fh.seek(-len(MCAP_MAGIC), os.SEEK_END)
        return fh.read() == MCAP_MAGIC


@pytest.mark.slow
def test_run_killed_with_sigkill_leaves_a_readable_mcap(tmp_path: Path) -> None:
    """An in-process run writes its logs from a writer process: killing the run with
    SIGKILL leaves that process to finish the file, which replay then reads."""
    import json
    import subprocess
    import sys
    import time

    from canconsensus.studies.replay import replay

    out = tmp_path / "out"
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "from canconsensus.sim.lockstep import run_cosim\n"
        "from canconsensus.scenario.model import load_scenario\n"
        "out = Path(sys.argv[1]); out.mkdir()\n"
        "run_cosim(load_scenario('paper').with_overrides(duration_s=600.0),"
        " log_paths=[out / 'run.mcap'])\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(out)])
    try:
        mcap = out / "run.mcap"
        deadline = time.monotonic() + 60
        while not (mcap.exists() and mcap.stat().st_size > 200_000):
            assert proc.poll() is None, "the run ended early"
            assert time.monotonic() < deadline, "no MCAP data after 60 s"
            time.sleep(0.2)
        proc.kill()  # SIGKILL
        proc.wait(10)
        deadline = time.monotonic() + 60
        # The writer process drains and closes the file: wait for the closing magic.
        while not _ends_with_magic(mcap):
            assert time.monotonic() < deadline, "the writer process never closed the MCAP"
            time.sleep(0.05)
        summary = replay(mcap, plots=False)
        assert summary["frames"] > 1000
        assert summary["damage"] is None, summary["damage"]  # closed properly, not truncated
        json.dumps(summary)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_decoded_json_equals_cantools_decode_for_every_gwcf_message(tmp_path: Path) -> None:
    """The writer's packed decoding gives what cantools' own decode gives, value for value."""
    from canconsensus.network.dbc import build_database
    from canconsensus.scenario.model import load_scenario

    db = build_database(load_scenario("paper"))
    rnd = random.Random(3)
    writer = McapWriter(tmp_path / "x.mcap", database=db)
    try:
        for m in db.messages:
            assert writer._decoded[m.frame_id].packing is not None
            for _ in range(100):
                data = bytes(rnd.getrandbits(8) for _ in range(m.length))
                msg = can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False)
                got = writer._decode(msg)
                assert got is not None
                want = m.decode(data, decode_choices=False)
                assert json.loads(got[1]) == json.loads(json.dumps(want)), m.name
            short = can.Message(arbitration_id=m.frame_id, data=b"", is_extended_id=False)
            assert writer._decode(short) is None
    finally:
        writer.stop()


def test_fast_frame_json_writes_what_the_json_module_writes() -> None:
    """The writer's one-format-string frame JSON is ``_dumps(frame_to_json(msg))``, byte for
    byte, for every kind of frame; a timestamp JSON cannot carry fails as it did."""
    from canconsensus.plugins.mcap_log import _dumps, _frame_json

    frames = [*make_frames(300, seed=5),
              can.Message(timestamp=1.5, arbitration_id=0x7FF, data=bytes(range(64)), is_fd=True,
                          bitrate_switch=True, error_state_indicator=True, channel="fd \"ü\""),
              can.Message(timestamp=2.0, is_error_frame=True, channel=0),
              can.Message(timestamp=1e-7, arbitration_id=5, is_remote_frame=True, dlc=3,
                          is_rx=False)]
    for msg in frames:
        assert _frame_json(msg) == _dumps(frame_to_json(msg))
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="not JSON compliant"):
            _frame_json(can.Message(timestamp=bad, arbitration_id=1))


def _message_fields(msg: can.Message) -> tuple[Any, ...]:
    return (msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame,
            msg.is_error_frame, msg.channel, msg.dlc, bytes(msg.data), msg.is_fd,
            msg.bitrate_switch, msg.error_state_indicator, msg.is_rx)


def _both_readings(data: bytes) -> tuple[Any, Any]:
    """What ``frame_from_record`` and the json module's way give of ``data``: the message's
    fields, or the type of the error."""
    from canconsensus.plugins.mcap_log import frame_from_record

    out = []
    for read in (lambda: frame_from_record(data, 7),
                 lambda: frame_from_json(json.loads(data), 7)):
        try:
            out.append(_message_fields(read()))
        except Exception as exc:  # the reader's caller skips these frames
            out.append(type(exc))
    return out[0], out[1]


def test_a_frame_record_reads_as_its_json_does() -> None:
    """Our writer's frame JSON, read without the json module, is every field the json
    module's reading gives; and JSON of any other shape (a foreign writer's) reads, or
    fails, as the json module's reading does."""
    from canconsensus.plugins.mcap_log import _FRAME_RECORD, _frame_json

    frames = [*make_frames(300, seed=6),
              can.Message(timestamp=1.5, arbitration_id=0x7FF, data=bytes(range(64)), is_fd=True,
                          bitrate_switch=True, error_state_indicator=True, channel="fd 1"),
              can.Message(timestamp=2.0, is_error_frame=True, channel=0),
              can.Message(timestamp=1e-7, arbitration_id=5, is_remote_frame=True, dlc=3,
                          is_rx=False),
              can.Message(timestamp=-0.0, arbitration_id=1, data=b"", channel="a"),
              can.Message(timestamp=123456789.123456789, arbitration_id=0x1FFFFFFF,
                          is_extended_id=True, data=b"\xff" * 8)]
    for msg in frames:
        data = _frame_json(msg)
        assert _FRAME_RECORD.fullmatch(data) is not None, data
        fast, slow = _both_readings(data)
        assert fast == slow, data
    base = _frame_json(can.Message(timestamp=1.5, arbitration_id=0x12, data=b"\x01\x02",
                                   is_extended_id=False, channel="can0")).decode()
    variants = [
        base.replace('"id":18', '"id":018'),  # no leading zeros in JSON: an error
        base.replace('"dlc":2', '"dlc":02'),
        base.replace('"dlc":2', '"dlc":2.0'),
        base.replace('"timestamp":1.5', '"timestamp":1.5e3'),
        base.replace('"timestamp":1.5', '"timestamp":NaN'),
        base.replace('"timestamp":1.5', '"timestamp":15'),
        base.replace('"timestamp":1.5', '"timestamp":01.5'),
        base.replace('"data":[1,2,0,0,0,0,0,0]', '"data":[1,2,300]'),  # 300 beyond dlc
        base.replace('"data":[1,2,0,0,0,0,0,0]', '"data":[1,300]'),
        base.replace('"data":[1,2,0,0,0,0,0,0]', '"data":[]'),
        base.replace('"data":[1,2,0,0,0,0,0,0]', '"data":[1.0,2]'),
        base.replace('"channel":"can0"', '"channel":""'),
        base.replace('"channel":"can0"', '"channel":"c\\u00e4n"'),
        base.replace('"channel":"can0"', '"channel":"c\x01n"'),
        base.replace('"channel":"can0"', '"channel":"cän"'),
        base.replace('"is_fd":false', '"is_fd":1'),
        base.replace('"is_rtr":false', '"is_rtr":true'),
        base.replace(",", ", "),
        base + " ",
        "\ufeff" + base,
        base.replace('"is_rx":true', '"is_rx":true,"is_rx":false'),
        '{"id":1,"dlc":0}',
        base[:-1],
    ]
    for text in variants:
        fast, slow = _both_readings(text.encode())
        assert fast == slow, text


def test_fast_decoded_json_writes_what_the_json_module_writes(tmp_path: Path) -> None:
    """The decoded signals' JSON of the paper's DBC is what ``_dumps`` of their dict gives
    (integer signals written straight from their raw values, scaled ones converted)."""
    import dataclasses

    from canconsensus.network.dbc import build_database
    from canconsensus.scenario.model import load_scenario

    db = build_database(load_scenario("paper"))
    rnd = random.Random(4)
    writer = McapWriter(tmp_path / "x.mcap", database=db)
    try:
        for m in db.messages:
            fast = writer._decoded[m.frame_id]
            assert fast.fields
            for _ in range(50):
                msg = can.Message(arbitration_id=m.frame_id, is_extended_id=False,
                                  data=bytes(rnd.getrandbits(8) for _ in range(m.length)))
                got = writer._decode(msg)
                writer._decoded[m.frame_id] = dataclasses.replace(fast, fields=(),
                                                                  raw_values=None)
                want = writer._decode(msg)  # through the dict and the json module
                writer._decoded[m.frame_id] = fast
                assert got == want, m.name
        # both kinds of signal were written: raw integers and converted (scaled) values,
        # and both kinds of message: all raw integers (one call) and not
        entries = writer._decoded.values()
        assert {conversion is None for entry in entries
                for _, conversion in entry.fields} == {True, False}
        assert {entry.raw_values is None for entry in entries} == {True, False}
    finally:
        writer.stop()


def test_a_one_signal_message_and_a_percent_sign_in_a_name_write_what_json_writes(
    tmp_path: Path
) -> None:
    """The template path holds for a message of one integer signal (one value, not a
    tuple) and for signal names with ``%`` in them (escaped in the template)."""
    import dataclasses

    db = Database(messages=[
        Message(frame_id=0x10, name="One", length=2, signals=[Signal("Level", 0, 16)]),
        Message(frame_id=0x11, name="Pct", length=3, signals=[
            Signal("Load%", 0, 8), Signal("%d", 8, 8, is_signed=True),
            Signal("Ratio%s", 16, 8, conversion=BaseConversion.factory(scale=0.25))]),
    ])
    writer = McapWriter(tmp_path / "x.mcap", database=db)
    try:
        assert writer._decoded[0x10].raw_values is not None
        for frame_id, data in ((0x10, b"\x34\x12"), (0x11, b"\x64\xff\x07")):
            fast = writer._decoded[frame_id]
            msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
            got = writer._decode(msg)
            writer._decoded[frame_id] = dataclasses.replace(fast, fields=(), raw_values=None)
            assert got == writer._decode(msg)
            writer._decoded[frame_id] = fast
        decoded = writer._decode(can.Message(arbitration_id=0x11, data=b"\x64\xff\x07",
                                             is_extended_id=False))
        assert decoded is not None
        assert decoded[1] == b'{"Load%":100,"%d":-1,"Ratio%s":1.75}'
    finally:
        writer.stop()


def test_fast_chunks_write_the_file_mcaps_writer_writes(
    tmp_path: Path, database: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the one-pack chunk builder the file is byte for byte the one mcap's own chunk
    builder writes (same frames, chunk boundaries and attachment times)."""
    from canconsensus.plugins import mcap_log

    monkeypatch.setattr(time, "time_ns", lambda: 1_700_000_000_000_000_000)
    frames = make_frames(3000, seed=2)
    for i, frame in enumerate(frames[::4]):
        frame.arbitration_id, frame.is_extended_id = 0x123, False
        frame.data = bytes([i % 256, 7, 200, 1])
        frame.dlc = 4

    def write(path: Path) -> bytes:
        with McapWriter(path, database=database, chunk_size=16 * 1024,
                        flush_interval=None) as writer:
            for frame in frames:
                writer.on_message_received(frame)
            writer.write_events("/faults", [{"t": 1.0, "kind": "loss"}])
        return path.read_bytes()

    with McapWriter(tmp_path / "check.mcap") as writer:  # the fast builder is the one used
        assert type(writer._writer._Writer__chunk_builder).__name__ == "FastChunkBuilder"
    fast = write(tmp_path / "fast.mcap")
    monkeypatch.setattr(mcap_log, "_use_fast_chunks", lambda writer: None)
    stock = write(tmp_path / "stock.mcap")
    assert len(list(StreamReader(io.BytesIO(stock)).records)) > 10  # several chunks
    assert stock == fast
