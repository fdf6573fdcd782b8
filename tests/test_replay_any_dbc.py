"""``replay --dbc`` with any DBC: per-message and per-sender wire figures, every frame once.

A site's DBC holds many other devices' messages. Without our message set it gives the
wire figures only (per message, per sender, totals); with it, the accuracy figures too.

Golden data in tests/data/foreign/, written by :func:`write_golden` (run this file as a
script to regenerate both; ``test_golden_files_are_what_the_generator_writes`` holds them
equal to it):

* ``site.dbc``: a site's DBC built with cantools' Database, Message and Signal: classic,
  extended, multiplexed and CAN FD messages, a message of two senders and one of none, a
  CANopen ``SYNC`` at our SYNC's ID, a foreign message at each of our STATE_0 and
  SENSOR_0 IDs, a ``SENSOR_TEMP`` whose name looks like ours, and one message never sent.
* ``site.log``: one second of its traffic as python-can's ``can.Logger`` writes a candump
  log (absolute timestamps, as a capture has them), with frames of IDs the DBC does not
  name, a remote frame, a frame too short for its message, and an error frame.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
from collections import OrderedDict
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from cantools.database.can import Database, Message, Node, Signal
from cantools.database.can.formats.dbc import DbcAttribute, DbcAttributeDefinition, DbcSpecifics

from canconsensus import api
from canconsensus.cli import main
from canconsensus.errors import DbcError, ParameterError
from canconsensus.network.dbc import build_database
from canconsensus.network.wire import FrameBits, message_frame_bits
from canconsensus.scenario.model import load_scenario
from canconsensus.studies.replay import (
    ERROR_FRAMES,
    NO_SENDER,
    UNKNOWN,
    MessageTraffic,
    SenderTraffic,
    read_log,
    replay,
)

DATA = Path(__file__).parent / "data" / "foreign"
SITE_DBC = DATA / "site.dbc"
SITE_LOG = DATA / "site.log"
T0 = 1_700_000_000.0  # a capture's absolute timestamps
BITRATE = 500_000  # the paper scenario's, the default measure
DATA_BITRATE = 2_000_000

ACCURACY_KEYS = ("final_position_error", "final_velocity_error", "rms_position_error",
                 "max_position_error", "settling_time_s")
#: IDs of the site that are also ours (SYNC, STATE_0, SENSOR_0): left out of a merged DBC
SHARED_IDS = (0x080, 0x100, 0x300)


# --------------------------------------------------------------------------------------
# golden data: the generator
# --------------------------------------------------------------------------------------


def _signal(name: str, start: int, length: int, **kw: Any) -> Signal:
    return Signal(name, start, length, "little_endian", **kw)


def site_database() -> Database:
    """A site's DBC: other devices' messages, none of ours."""
    bus_type = DbcAttributeDefinition("BusType", default_value="CAN", type_name="STRING")
    fd = DbcSpecifics(attributes=OrderedDict(BusType=DbcAttribute("CAN FD", bus_type)),
                      attribute_definitions=OrderedDict(BusType=bus_type))
    messages = [
        Message(0x080, "SYNC", 0, [], senders=["GATEWAY"], comment="CANopen SYNC"),
        Message(0x100, "EngineSpeed", 8, [_signal("EngineRPM", 0, 16),
                                          _signal("Throttle", 16, 8)], senders=["ECU_ENGINE"]),
        Message(0x1A0, "BrakeStatus", 2, [_signal("BrakePressure", 0, 12)],
                senders=["ECU_BRAKE"]),
        Message(0x300, "WheelSpeeds", 8, [_signal(f"Wheel{i}", 16 * i, 16) for i in range(4)],
                senders=["ECU_BRAKE", "GATEWAY"]),
        Message(0x3F0, "SENSOR_TEMP", 2, [_signal("SENSOR_TEMP_VALUE", 0, 16, is_signed=True)],
                senders=["ECU_ENGINE"]),
        Message(0x400, "GatewayMux", 8, [
            _signal("MuxId", 0, 8, is_multiplexer=True),
            _signal("Voltage", 8, 16, multiplexer_ids=[0], multiplexer_signal="MuxId"),
            _signal("Current", 8, 16, multiplexer_ids=[1], multiplexer_signal="MuxId"),
        ], senders=["GATEWAY"]),
        Message(0x410, "OdometerTotal", 4, [_signal("Odometer", 0, 32)], senders=["ECU_ENGINE"]),
        Message(0x500, "CameraObjects", 64, [_signal("ObjectCount", 0, 8)], is_fd=True,
                senders=["GATEWAY"]),
        Message(0x700, "Heartbeat", 1, [_signal("Alive", 0, 8)]),
        Message(0x18DA10F1, "DiagRequest", 8, [_signal("ServiceId", 0, 8)],
                is_extended_frame=True, senders=["DIAG_TOOL"]),
    ]
    nodes = [Node(n) for n in ("DIAG_TOOL", "ECU_BRAKE", "ECU_ENGINE", "GATEWAY")]
    db = Database(messages=messages, nodes=nodes, version="", dbc_specifics=fd)
    db.refresh()
    return db


def site_frames() -> list[can.Message]:
    """One second of the site's traffic, in time order."""
    out: list[can.Message] = []

    def frame(ms: float, frame_id: int, data: bytes = b"", **kw: Any) -> None:
        out.append(can.Message(timestamp=T0 + ms / 1000, arbitration_id=frame_id,
                               is_extended_id=kw.pop("extended", False), data=data, **kw))

    for k in range(100):  # every 10 ms
        t = 10.0 * k
        frame(t, 0x080)
        frame(t + 0.3, 0x100, (800 + 37 * k).to_bytes(2, "little") + bytes([k % 256]) + bytes(5))
        frame(t + 0.6, 0x300, b"".join((1000 + 13 * k + w).to_bytes(2, "little")
                                       for w in range(4)))
        if k % 2 == 0:
            frame(t + 1.0, 0x1A0, (k * 41 % 4096).to_bytes(2, "little"))
        if k % 5 == 0:
            mux = (k // 5) % 2
            frame(t + 1.5, 0x400, bytes([mux]) + (12000 + k).to_bytes(2, "little") + bytes(5))
            frame(t + 2.0, 0x500, bytes([k % 7]) + bytes(range(63)), is_fd=True,
                  bitrate_switch=True)
        if k % 10 == 0:
            frame(t + 2.5, 0x3F0, (-40 + k).to_bytes(2, "little", signed=True))
            frame(t + 3.0, 0x700, bytes([k // 10]))
            frame(t + 3.5, 0x123, bytes([0xAA, k, 0x55, 0, 0xFF, 0x0F, 0xF0, k ^ 0x5A]))
    for ms in (105.2, 555.2):
        frame(ms, 0x7DF, bytes([0x02, 0x01, 0x0C, 0, 0, 0, 0, 0]))  # OBD request: nobody's
        frame(ms + 0.4, 0x18FEF100, bytes(range(8)), extended=True)  # J1939, not in the DBC
    for ms in (205.7, 405.7, 805.7):
        frame(ms, 0x18DA10F1, bytes([0x02, 0x10, 0x03, 0, 0, 0, 0, 0]), extended=True)
    frame(333.3, 0x1A0, is_remote_frame=True)  # a request for BrakeStatus (candump: no DLC)
    frame(444.4, 0x100, bytes([1, 2, 3, 4]))  # too short for EngineSpeed
    frame(666.6, 0, bytes(8), is_error_frame=True)
    out.sort(key=lambda m: m.timestamp)
    return out


def write_golden(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "site.dbc").write_text(site_database().as_dbc_string())
    with can.Logger(folder / "site.log") as logger:
        for msg in site_frames():
            logger.on_message_received(msg)


# --------------------------------------------------------------------------------------
# hand computation
# --------------------------------------------------------------------------------------


def bits_of(msg: can.Message) -> FrameBits:
    try:
        return message_frame_bits(msg)
    except ValueError:  # an error frame: no wire layout, in no wire figure
        return FrameBits(0, 0)


def expected_by_message(frames: list[can.Message], db: Database) -> dict[str, list[int]]:
    """[frames, wire bits, data-phase bits] per message name, UNKNOWN and ERROR_FRAMES."""
    names = {(m.frame_id, m.is_extended_frame): m.name for m in db.messages}
    out: dict[str, list[int]] = {m.name: [0, 0, 0] for m in db.messages}
    out[UNKNOWN] = [0, 0, 0]
    for f in frames:
        key = ERROR_FRAMES if f.is_error_frame else names.get(
            (f.arbitration_id, f.is_extended_id), UNKNOWN)
        b = bits_of(f)
        counts = out.setdefault(key, [0, 0, 0])
        counts[0] += 1
        counts[1] += b.total
        counts[2] += b.data
    return out


def assert_sums_equal_totals(summary: dict[str, Any]) -> None:
    """Every frame counts exactly once, per message and per sender."""
    for key in ("by_message", "by_sender"):
        parts = summary[key].values()
        assert sum(p["frames"] for p in parts) == summary["frames"], key
        assert sum(p["wire_bits"] for p in parts) == summary["wire_bits"], key
        assert sum(p["wire_bits_data"] for p in parts) == summary["wire_bits_data"], key
        assert sum(p["bits_per_second"] for p in parts) == pytest.approx(
            summary["bits_per_second"], rel=1e-12), key
        # the loads of every bus added up (the headline is the busiest bus's)
        assert sum(p["bus_load"] for p in parts) == pytest.approx(
            sum(c["bus_load"] for c in summary["by_channel"].values()), rel=1e-12), key
    assert sum(len(s["messages"]) for s in summary["by_sender"].values()) == len(
        summary["by_message"])


def cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main.main(argv)
    return code, out.getvalue(), err.getvalue()


# --------------------------------------------------------------------------------------
# the golden files
# --------------------------------------------------------------------------------------


def test_golden_files_are_what_the_generator_writes() -> None:
    def shape(db: Database) -> list[tuple[Any, ...]]:
        return [(m.name, m.frame_id, m.is_extended_frame, m.is_fd, m.length, m.senders,
                 m.is_multiplexed(), sorted(s.name for s in m.signals)) for m in db.messages]

    loaded = cantools.database.load_file(str(SITE_DBC), database_format="dbc", strict=True)
    assert isinstance(loaded, Database)
    assert shape(loaded) == shape(site_database())
    got, want = list(read_log(SITE_LOG)), site_frames()
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        assert a.timestamp == pytest.approx(b.timestamp, abs=1e-6)
        assert a.is_error_frame == b.is_error_frame
        if a.is_error_frame:  # candump keeps an error frame's class, not its bytes
            continue
        for attr in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_fd",
                     "bitrate_switch", "dlc"):
            assert getattr(a, attr) == getattr(b, attr), (attr, a, b)
        assert bytes(a.data) == bytes(b.data)
        assert bits_of(a) == bits_of(b)


# --------------------------------------------------------------------------------------
# a site's DBC without our messages: wire figures only
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def site() -> dict[str, Any]:
    return replay(SITE_LOG, dbc=SITE_DBC, plots=False)


def test_foreign_dbc_is_not_refused_and_gives_no_accuracy(site: dict[str, Any]) -> None:
    assert site["foreign_dbc"] is True
    assert site["dbc_source"] == str(SITE_DBC)
    assert site["scenario"] == "paper"
    assert site["bitrate"] == BITRATE
    for key in ACCURACY_KEYS:
        assert key not in site
    assert api.ReplayResult(site).accuracy is None
    assert api.ReplayResult(site).traffic.frames == len(site_frames())


def test_every_frame_counts_in_the_wire_figures(site: dict[str, Any]) -> None:
    frames = site_frames()
    assert site["frames"] == len(frames)
    assert site["wire_bits"] == sum(bits_of(f).total for f in frames)
    assert site["wire_bits_data"] == sum(bits_of(f).data for f in frames)
    assert site["fd_frames"] == sum(f.is_fd for f in frames)
    assert_sums_equal_totals(site)


def test_unknown_and_malformed_frames(site: dict[str, Any]) -> None:
    db = site_database()
    known = {(m.frame_id, m.is_extended_frame) for m in db.messages}
    unknown = [f for f in site_frames()
               if not f.is_error_frame and (f.arbitration_id, f.is_extended_id) not in known]
    assert len(unknown) == 14
    assert site["unknown_frames"] == len(unknown)
    assert site["by_message"][UNKNOWN]["frames"] == len(unknown)
    assert site["by_message"][UNKNOWN]["wire_bits"] == sum(bits_of(f).total for f in unknown)
    assert site["unknown_frame_ids"] == ["0x123", "0x7DF", "0x18FEF100"]
    # the remote frame and the short frame (in the wire figures, under their message's ID)
    # and the error frame (in none)
    assert site["malformed_frames"] == 3
    assert site["by_message"][ERROR_FRAMES]["frames"] == 1
    assert site["by_message"][ERROR_FRAMES]["wire_bits"] == 0


def test_per_message_figures_are_the_hand_computed_ones(site: dict[str, Any]) -> None:
    db = site_database()
    frames = site_frames()
    timed = [f.timestamp for f in frames if not f.is_error_frame]
    duration = timed[-1] - timed[0]
    assert site["wire_duration_s"] == pytest.approx(duration, rel=1e-12)
    want = expected_by_message(frames, db)
    assert list(site["by_message"]) == [
        "SYNC", "EngineSpeed", "BrakeStatus", "WheelSpeeds", "SENSOR_TEMP", "GatewayMux",
        "OdometerTotal", "CameraObjects", "Heartbeat", "DiagRequest", UNKNOWN, ERROR_FRAMES,
    ]
    for name, (n, bits, data) in want.items():
        got = site["by_message"][name]
        assert (got["frames"], got["wire_bits"], got["wire_bits_data"]) == (n, bits, data), name
        assert got["wire_bits_nominal"] == bits - data
        assert got["bits_per_second"] == pytest.approx(bits / duration, rel=1e-9), name
        seconds = FrameBits(bits - data, data).seconds(BITRATE, DATA_BITRATE)
        assert got["bus_time_s"] == pytest.approx(seconds, rel=1e-12), name
        assert got["bus_load"] == pytest.approx(seconds / duration, rel=1e-9), name
    assert site["by_message"]["OdometerTotal"]["frames"] == 0  # in the DBC, never sent
    assert site["by_message"]["CameraObjects"]["wire_bits_data"] > 0  # FD with BRS
    first = site["by_message"]["DiagRequest"]
    assert (first["frame_id"], first["extended"], first["senders"]) == (
        0x18DA10F1, True, ["DIAG_TOOL"])
    assert site["by_message"]["WheelSpeeds"]["senders"] == ["ECU_BRAKE", "GATEWAY"]
    assert site["by_message"]["Heartbeat"]["senders"] == []
    assert MessageTraffic.from_dict(first).as_dict() == first


def test_per_sender_figures_are_the_sums_of_their_messages(site: dict[str, Any]) -> None:
    want = expected_by_message(site_frames(), site_database())
    groups = {
        "DIAG_TOOL": ["DiagRequest"],
        "ECU_BRAKE": ["BrakeStatus"],
        "ECU_BRAKE, GATEWAY": ["WheelSpeeds"],  # either may send it: counted once, jointly
        "ECU_ENGINE": ["EngineSpeed", "SENSOR_TEMP", "OdometerTotal"],
        "GATEWAY": ["SYNC", "GatewayMux", "CameraObjects"],
        NO_SENDER: ["Heartbeat"],
        UNKNOWN: [UNKNOWN],
        ERROR_FRAMES: [ERROR_FRAMES],
    }
    assert list(site["by_sender"]) == list(groups)
    for sender, names in groups.items():
        got = site["by_sender"][sender]
        assert got["messages"] == names
        for i, key in enumerate(("frames", "wire_bits", "wire_bits_data")):
            assert got[key] == sum(want[n][i] for n in names), (sender, key)
        assert got["bits_per_second"] == pytest.approx(
            sum(site["by_message"][n]["bits_per_second"] for n in names), rel=1e-12)
        assert SenderTraffic.from_dict(got).as_dict() == got


def test_another_bitrate(site: dict[str, Any]) -> None:
    slow = replay(SITE_LOG, dbc=SITE_DBC, plots=False, bitrate=250_000)
    assert slow["bitrate"] == 250_000
    assert slow["wire_bits"] == site["wire_bits"]
    assert slow["bits_per_second"] == site["bits_per_second"]
    engine = slow["by_message"]["EngineSpeed"]
    assert engine["bus_load"] == pytest.approx(2 * site["by_message"]["EngineSpeed"]["bus_load"])
    assert_sums_equal_totals(slow)
    with pytest.raises(ParameterError, match=r"^bitrate: must be an integer"):
        replay(SITE_LOG, dbc=SITE_DBC, plots=False, bitrate=5)


def test_other_log_formats_give_the_same_breakdown(site: dict[str, Any],
                                                    tmp_path: Path) -> None:
    """The generic path (python-can's messages, not the candump fast path) counts alike."""
    path = tmp_path / "site.blf"
    with can.Logger(path) as logger:
        for msg in site_frames():
            logger.on_message_received(msg)
    got = replay(path, dbc=SITE_DBC, plots=False)
    for key in ("frames", "wire_bits", "unknown_frames", "malformed_frames",
                "unknown_frame_ids"):
        assert got[key] == site[key], key
    for name, rec in site["by_message"].items():
        assert got["by_message"][name]["wire_bits"] == rec["wire_bits"], name
        assert got["by_message"][name]["frames"] == rec["frames"], name
    assert_sums_equal_totals(got)


def test_cli_prints_and_writes_the_breakdown(site: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "out"
    code, stdout, stderr = cli(["replay", str(SITE_LOG), "--dbc", str(SITE_DBC),
                                "--out", str(out), "--no-plots"])
    assert (code, stderr) == (0, "")
    lines = stdout.splitlines()
    assert lines[0].startswith(f"{SITE_LOG}: {site['frames']} frames")
    assert "none of our messages in the DBC, no accuracy figures" in lines[0]
    assert "14 frames unknown to the DBC" in lines[0]
    assert lines[1] == f"by sender ({SITE_DBC}):"
    assert "by message:" in lines
    assert any(line.split()[:3] == ["DiagRequest", "0x18DA10F1", "3"] for line in lines)
    assert any(line.split()[:4] == ["(unknown)", "3", "IDs", "14"] for line in lines)
    assert lines[-1] == "  (1 of the DBC's messages not in the log)"
    written = json.loads((out / "summary.json").read_text())
    for key in ("by_message", "by_sender", "unknown_frame_ids", "foreign_dbc", "frames"):
        assert written[key] == site[key], key
    code, stdout, _ = cli(["replay", str(SITE_LOG), "--dbc", str(SITE_DBC), "--no-plots",
                           "-b", "250000"])
    assert code == 0
    # the nominal bits take twice as long; the FD data phases keep the data bitrate
    slow = (site["wire_bits_nominal"] / 250_000 + site["wire_bits_data"] / DATA_BITRATE)
    assert f"bus load {100 * slow / site['wire_duration_s']:.1f} %" in stdout


# --------------------------------------------------------------------------------------
# our own DBC: the figures of today, and the breakdown
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ours(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("ours")
    dbc, run = folder / "paper.dbc", folder / "run"
    assert cli(["dbc", "paper", "-o", str(dbc)])[0] == 0
    code, _, stderr = cli(["run", "paper", "--duration", "1", "--out", str(run), "--no-plots",
                           "--log-format", "log"])
    assert code == 0, stderr
    return {"dbc": dbc, "log": run / "run.log", "folder": folder}


#: Keys that say where the figures came from or how fast they were made, not what they are.
PROVENANCE = ("dbc_source", "elapsed_s", "frames_per_second_decoded")


def test_our_dbc_gives_the_figures_without_it(ours: dict[str, Path]) -> None:
    plain = replay(ours["log"], plots=False)
    given = replay(ours["log"], dbc=ours["dbc"], plots=False)
    assert given["foreign_dbc"] is False
    assert set(plain) == set(given)
    for key in set(plain) - set(PROVENANCE):
        if isinstance(plain[key], float) and math.isnan(plain[key]):
            assert math.isnan(given[key]), key
        else:
            assert given[key] == plain[key], key
    for key in ACCURACY_KEYS:
        assert key in given
    assert given["unknown_frames"] == 0
    assert given["by_message"][UNKNOWN]["frames"] == 0
    assert_sums_equal_totals(given)
    assert set(given["by_sender"]) == {"PLANT", "LEADER", "FOLLOWER_1", "FOLLOWER_2",
                                       "FOLLOWER_3", UNKNOWN}
    # per class and per message agree: SENSOR frames are the SENSOR_i messages
    sensors = [v for k, v in given["by_message"].items() if k.startswith("SENSOR_")]
    assert sum(v["wire_bits"] for v in sensors) == given["by_class"]["SENSOR"]["wire_bits"]


def test_cli_with_our_dbc_adds_the_tables(ours: dict[str, Path]) -> None:
    code, without, _ = cli(["replay", str(ours["log"]), "--no-plots"])
    assert code == 0
    assert len(without.splitlines()) == 1  # unchanged without --dbc
    code, stdout, _ = cli(["replay", str(ours["log"]), "--dbc", str(ours["dbc"]), "--no-plots"])
    assert code == 0
    lines = stdout.splitlines()
    assert lines[0] == without.strip()
    assert "final error" in lines[0]
    assert lines[1] == f"by sender ({ours['dbc']}):"
    assert any(line.split()[:2] == ["SYNC", "0x080"] for line in lines)


def test_a_site_dbc_holding_our_messages_gives_both(ours: dict[str, Path],
                                                    tmp_path: Path) -> None:
    """Our message set plus the site's (but for the IDs both use): accuracy as with our
    own DBC, and the site's frames known, not unknown; a name like ours is not ours."""
    scenario = load_scenario("paper")
    site_db = site_database()
    merged = Database(
        messages=[*build_database(scenario).messages,
                  *(m for m in site_db.messages if m.frame_id not in SHARED_IDS)],
        nodes=[*build_database(scenario).nodes, *site_db.nodes],
        version="", dbc_specifics=site_db.dbc)
    merged.refresh()
    dbc = tmp_path / "merged.dbc"
    dbc.write_text(merged.as_dbc_string())
    # the site's frames (but for the shared IDs) during the run: its clock starts at 0
    extra = [f for f in site_frames() if f.arbitration_id not in SHARED_IDS]
    log = tmp_path / "merged.log"
    with can.Logger(log) as logger:
        for f in sorted([*read_log(ours["log"]), *extra], key=lambda m: m.timestamp):
            if f in extra:
                f.timestamp -= T0
            logger.on_message_received(f)
    alone = replay(ours["log"], dbc=ours["dbc"], plots=False)
    both = replay(log, dbc=dbc, plots=False)
    assert both["foreign_dbc"] is False
    for key in ACCURACY_KEYS:
        assert both[key] == alone[key], key
    assert both["frames"] == alone["frames"] + len(extra)
    unknown = [f for f in extra if f.arbitration_id in (0x123, 0x7DF, 0x18FEF100)]
    assert both["unknown_frames"] == len(unknown)
    want = expected_by_message(extra, site_db)
    for name in ("BrakeStatus", "SENSOR_TEMP", "GatewayMux", "CameraObjects", "DiagRequest"):
        got = both["by_message"][name]
        assert [got["frames"], got["wire_bits"], got["wire_bits_data"]] == want[name], name
    for name in ("SYNC", "SENSOR_0", "STATE_1"):
        for key, value in alone["by_message"][name].items():
            want_value = pytest.approx(value, rel=1e-12) if isinstance(value, float) else value
            assert both["by_message"][name][key] == want_value, (name, key)
    assert_sums_equal_totals(both)


# --------------------------------------------------------------------------------------
# bad input: one line
# --------------------------------------------------------------------------------------


def test_bad_dbc_files_are_one_clear_line(ours: dict[str, Path], tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.dbc"
    garbage.write_text('VERSION ""\nBO_ 12x3 Broken: 8 ECU\n SG_ oops\n')
    empty = tmp_path / "empty.dbc"
    empty.write_text('VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: ECU\n')
    twice = tmp_path / "twice.dbc"
    db = Database(messages=[Message(0x10, "A", 1, [_signal("a", 0, 8)]),
                            Message(0x10, "B", 1, [_signal("b", 0, 8)])], strict=False)
    twice.write_text(db.as_dbc_string())
    single = tmp_path / "single.dbc"  # some of our messages, not the paper scenario's set
    assert cli(["dbc", "single", "-o", str(single)])[0] == 0
    cases = {
        tmp_path / "missing.dbc": "no such DBC file",
        garbage: "not a valid DBC file",
        empty: "defines no messages",
        twice: "is given to two messages, A and B",
        single: "is missing",
    }
    for path, says in cases.items():
        code, stdout, stderr = cli(["replay", str(ours["log"]), "--dbc", str(path),
                                    "--out", str(tmp_path / "no"), "--no-plots"])
        assert code == 1, path
        assert stdout == ""
        assert len(stderr.strip().splitlines()) == 1, stderr
        assert "Traceback" not in stderr
        assert str(path) in stderr
        assert says in stderr, stderr
        with pytest.raises(DbcError, match=says):
            replay(ours["log"], dbc=path, plots=False)
    assert not (tmp_path / "no").exists()  # refused before anything was written
    code, _, stderr = cli(["replay", str(ours["log"]), "-b", "5", "--no-plots"])
    assert code == 1
    assert stderr.strip().splitlines() == [
        "canconsensus replay: error: bitrate: must be an integer in 1000..1000000, got 5"]


if __name__ == "__main__":  # regenerate the golden files
    write_golden(DATA)
    print(f"wrote {SITE_DBC} and {SITE_LOG}")
