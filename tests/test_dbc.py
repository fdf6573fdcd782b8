"""The DBC: generated from the scenario, committed as dbc/gwcf.dbc, checked on load."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import can
import cantools
import pytest

from canconsensus.errors import DbcError
from canconsensus.network.codec import FrameCodec, SentFrame, sent_frame
from canconsensus.network.dbc import build_database, dbc_text, load_database
from canconsensus.network.ids import CMD_BASE, SENSOR_BASE, STATE_BASE, SYNC_ID
from canconsensus.scenario.model import Scenario

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "dbc" / "gwcf.dbc"


def test_committed_dbc_equals_generated(paper: Scenario) -> None:
    assert GOLDEN.read_bytes() == dbc_text(paper).encode("utf-8")


def test_dbc_content(paper: Scenario) -> None:
    db = cantools.database.load_file(str(GOLDEN))
    names = {n.name for n in db.nodes}
    assert names == {"PLANT", "LEADER", "FOLLOWER_1", "FOLLOWER_2", "FOLLOWER_3", "LOGGER"}
    q = paper.make_quantizer()
    for m in db.messages:
        used = sum(s.length for s in m.signals)
        assert m.length == math.ceil(used / 8), m.name  # smallest DLC
        assert m.comment
        for s in m.signals:
            assert s.comment, s.name
            assert s.receivers, s.name
    assert db.get_message_by_frame_id(SYNC_ID).senders == ["PLANT"]
    cmd = db.get_message_by_name("CMD_2")
    assert cmd.frame_id == CMD_BASE + 2
    assert cmd.get_signal_by_name("CMD_2_Q").length == q.bits == 12
    state = db.get_message_by_name("STATE_0")
    assert state.frame_id == STATE_BASE
    assert state.senders == ["LEADER"]
    # The leader talks to followers 1 and 3 only (plus the logger and the zoom master).
    assert set(state.get_signal_by_name("STATE_0_POS").receivers) == {
        "FOLLOWER_1", "FOLLOWER_3", "LOGGER", "PLANT"
    }
    assert state.get_signal_by_name("STATE_0_POS").length == paper.differential.position_bits
    sensor = db.get_message_by_name("SENSOR_1")
    assert sensor.frame_id == SENSOR_BASE + 1
    assert sensor.get_signal_by_name("SENSOR_1_POS").unit == "m"
    # Priorities: SYNC < STATE < CMD < SENSOR (lower ID wins arbitration).
    assert SYNC_ID < STATE_BASE < CMD_BASE < SENSOR_BASE


def test_canmatrix_reads_the_dbc() -> None:
    canmatrix_formats = pytest.importorskip("canmatrix.formats")
    db = canmatrix_formats.loadp_flat(str(GOLDEN))
    frames = {f.name: f for f in db.frames}
    assert len(frames) == 16  # SYNC, STATE and REFRESH x4, CMD x3, SENSOR x4
    assert frames["SYNC"].arbitration_id.id == SYNC_ID
    assert frames["CMD_1"].size == 5
    sig = frames["STATE_2"].signal_by_name("STATE_2_POS")
    assert sig.size == 12
    assert sig.is_signed


def test_codec_round_trip(paper: Scenario) -> None:
    codec = FrameCodec(build_database(paper), paper)
    msg = codec.state(2, 17, -3, 2047, -2047, True, 0.17)
    d = codec.decode(msg)
    assert d is not None
    assert (d.kind, d.agent) == ("STATE", 2)
    crc = d.values.pop("CRC")
    assert d.values == {"BETA": -3, "SAT": 1, "CNT": 1, "POS": 2047, "VEL": -2047}
    assert d.crc_ok is True
    assert msg.data[0] == crc  # E2E Profile 1: the CRC in byte 0, the counter in byte 1
    assert msg.data[1] & 0x0F == 17 % 16
    bad = can.Message(arbitration_id=msg.arbitration_id,
                      data=bytes([msg.data[0] ^ 1]) + bytes(msg.data[1:]),
                      is_extended_id=False)
    assert codec.decode(bad).crc_ok is False  # type: ignore[union-attr]
    s = codec.decode(codec.sensor(0, 5, 123456789, -654321, 0.05))
    assert s is not None
    assert s.values == {"CNT": 5, "POS": 123456789, "VEL": -654321}
    assert codec.decode(can.Message(arbitration_id=0x7FF, data=b"\0", is_extended_id=False)) is None
    # A frame too short for its message is not read.
    short = can.Message(arbitration_id=SYNC_ID, data=b"\1", is_extended_id=False)
    assert codec.decode(short) is None


def test_mismatched_dbc_is_one_clear_error(tmp_path: Path, paper: Scenario) -> None:
    narrow = paper.with_overrides(extra={"states": {"position_bits": 8}})
    path = tmp_path / "narrow.dbc"
    path.write_text(dbc_text(narrow), encoding="utf-8")
    with pytest.raises(DbcError, match=r"STATE_0_POS is 8 bits.*needs 12 bits"):
        load_database(path, paper)
    text = GOLDEN.read_text("utf-8")
    start = text.index("BO_ 514 CMD_2")  # 0x202
    end = text.index("BO_", start + 3)
    missing = tmp_path / "missing.dbc"
    missing.write_text(text[:start] + text[end:], encoding="utf-8")
    with pytest.raises(DbcError, match=r"message CMD_2 \(0x202\) is missing"):
        load_database(missing, paper)
    # two messages on one frame ID: cantools keeps the second and only warns, and the
    # check then said "signal SENSOR_0_CNT is missing", which was not the problem
    assert "BO_ 769 SENSOR_1:" in text
    twice = tmp_path / "twice.dbc"
    twice.write_text(text.replace("BO_ 769 SENSOR_1:", "BO_ 768 SENSOR_1:"), encoding="utf-8")
    with pytest.raises(DbcError, match=r"frame ID 0x300 is given to two messages, "
                                       r"SENSOR_0 and SENSOR_1"):
        load_database(twice, paper)
    broken = tmp_path / "broken.dbc"
    broken.write_text("BO_ this is not a DBC", encoding="utf-8")
    with pytest.raises(DbcError, match="not a valid DBC"):
        load_database(broken, paper)
    assert load_database(GOLDEN, paper).get_message_by_name("SYNC").frame_id == SYNC_ID


def test_e2e_frames_equal_a_full_cantools_encode(paper: Scenario) -> None:
    """The CRC written into byte 0 is exactly what cantools encodes for the CRC signal."""
    db = build_database(paper)
    codec = FrameCodec(db, paper)
    for msg in (codec.state(1, 9, -2, 100, -5, False, 0.0), codec.cmd(3, 4, 0, -77, True, 0.0),
                codec.refresh(0, 50, 1_234_567, -890, 0.0)):
        m = db.get_message_by_frame_id(msg.arbitration_id)
        values = m.decode(bytes(msg.data), decode_choices=False, scaling=False)
        again = m.encode(values, scaling=False, padding=False, strict=False)
        assert bytes(msg.data) == bytes(again)
        assert codec.decode(msg).crc_ok is True  # type: ignore[union-attr]


def test_float32_states_go_through_cantools(paper: Scenario) -> None:
    scenario = paper.with_overrides(state_coding="float32")
    db = build_database(scenario)
    codec = FrameCodec(db, scenario)
    msg = codec.state(2, 3, 0, 1.5, -0.25, False, 0.0)
    assert msg.arbitration_id not in codec._packing
    m = db.get_message_by_frame_id(msg.arbitration_id)
    assert m.decode(bytes(msg.data)) == {"STATE_2_POS": 1.5, "STATE_2_VEL": -0.25}
    assert codec.decode(msg).values == {"POS": 1.5, "VEL": -0.25}  # type: ignore[union-attr]


@pytest.mark.parametrize("fd", [False, True])
def test_a_sent_frame_copies_as_python_can_copies_a_message(fd: bool) -> None:
    """SentFrame's deep copy (what the virtual bus gives each receiver) is python-can's own
    deep copy of the same message: a plain can.Message, every attribute equal, its own
    bytearray."""
    fields = {"timestamp": 1.25, "arbitration_id": 0x181, "is_extended_id": False,
              "channel": "ch", "data": bytes(range(12 if fd else 8)), "is_fd": fd,
              "bitrate_switch": fd, "error_state_indicator": fd, "is_rx": False}
    sent, plain = SentFrame(**fields), can.Message(**fields)
    mine, theirs = copy.deepcopy(sent), copy.deepcopy(plain)
    assert type(mine) is can.Message
    assert all(getattr(mine, name) == getattr(theirs, name) and
               type(getattr(mine, name)) is type(getattr(theirs, name))
               for name in can.Message.__slots__ if name != "__weakref__")
    assert mine.data is not sent.data
    mine.data[0] ^= 0xFF
    assert sent.data[0] == 0


@pytest.mark.parametrize(("fd", "brs"), [(False, False), (True, False), (True, True)])
def test_sent_frame_sets_what_the_constructor_sets(fd: bool, brs: bool) -> None:
    """The codec's frames are built without can.Message's constructor: every attribute,
    and its type, as the constructor gives them."""
    data = bytes(range(12 if fd else 8))
    fast = sent_frame(0x181, data, 1.25, fd, brs)
    slow = SentFrame(arbitration_id=0x181, data=data, is_extended_id=False, timestamp=1.25,
                     is_fd=fd, bitrate_switch=brs)
    assert type(fast) is SentFrame
    for name in can.Message.__slots__:
        if name != "__weakref__":
            assert getattr(fast, name) == getattr(slow, name), name
            assert type(getattr(fast, name)) is type(getattr(slow, name)), name
    assert fast.equals(slow, timestamp_delta=None)


def test_the_codec_sends_sent_frames(paper: Scenario) -> None:
    codec = FrameCodec(build_database(paper), paper)
    msg = codec.sync(3, 0, 0.03)
    assert isinstance(msg, SentFrame)
    assert isinstance(msg.data, bytearray)
    bus_a = can.Bus(interface="virtual", channel="sent-frame", preserve_timestamps=True)
    bus_b = can.Bus(interface="virtual", channel="sent-frame", preserve_timestamps=True)
    try:
        bus_a.send(msg)
        got = bus_b.recv(1)
    finally:
        bus_a.shutdown()
        bus_b.shutdown()
    assert got is not None
    assert type(got) is can.Message
    assert (got.arbitration_id, bytes(got.data), got.timestamp) == (
        msg.arbitration_id, bytes(msg.data), 0.03)
