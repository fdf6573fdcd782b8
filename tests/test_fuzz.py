"""Bad input of every kind: one clear error (or a clean partial result), never a crash or a hang."""

from __future__ import annotations

import signal
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import pytest
from cantools.database.can import Database
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canconsensus.errors import CanConsensusError, DbcError, LogFormatError, ScenarioError
from canconsensus.network.codec import FrameCodec
from canconsensus.network.dbc import build_database, dbc_text, load_database
from canconsensus.network.e2e import e2e_crc
from canconsensus.scenario.model import Scenario, load_scenario
from canconsensus.sim.lockstep import make_node
from canconsensus.sim.nodes.base import BACKBONE, Node
from canconsensus.studies.replay import read_log, replay

FUZZ = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
PAPER_TOML = (
    Path(__file__).resolve().parents[1] / "src/canconsensus/scenario/builtin/paper.toml"
).read_text()


@contextmanager
def time_limit(seconds: int) -> Iterator[None]:
    """Fail (instead of hanging) if the block takes longer than ``seconds``."""

    def alarm(signum: int, frame: object) -> None:
        raise TimeoutError(f"took longer than {seconds} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _mutations() -> st.SearchStrategy[str]:
    """The paper scenario with one line replaced, dropped or duplicated, or random text."""
    lines = PAPER_TOML.splitlines()
    junk = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=40)
    values = st.one_of(
        st.integers(-10**12, 10**12).map(str), st.floats(allow_nan=True).map(repr),
        st.sampled_from(['"x"', "true", "[]", "[1, [2]]", "{}", "nan", "inf", "-0.0", '""']),
        junk,
    )

    @st.composite
    def mutate(draw: st.DrawFn) -> str:
        out = list(lines)
        i = draw(st.integers(0, len(out) - 1))
        action = draw(st.sampled_from(["value", "drop", "dup", "junk"]))
        if action == "value" and "=" in out[i]:
            key = out[i].split("=", 1)[0]
            out[i] = f"{key}= {draw(values)}"
        elif action == "drop":
            del out[i]
        elif action == "dup":
            out.insert(i, out[i])
        else:
            out[i] = draw(junk)
        return "\n".join(out) + "\n"

    return st.one_of(mutate(), junk)


@FUZZ
@given(text=_mutations())
def test_scenario_files_fail_with_one_named_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "fuzz.toml"
    path.write_text(text, encoding="utf-8")
    with time_limit(20):
        try:
            scenario = load_scenario(path)
        except ScenarioError as exc:
            message = str(exc)
            assert message.startswith(str(path)), message
            assert "\n" not in message.strip() or "TOML" in message
            return
    # Accepted: it must then be a consistent scenario.
    assert isinstance(scenario, Scenario)
    assert scenario.n_steps >= 1
    tomllib.loads(scenario.to_toml())


@pytest.mark.slow
@FUZZ
@given(data=st.data())
def test_dbc_files_fail_with_one_error(
    tmp_path: Path, paper: Scenario, data: st.DataObject
) -> None:
    text = dbc_text(paper)
    lines = text.splitlines()
    i = data.draw(st.integers(0, len(lines) - 1))
    action = data.draw(st.sampled_from(["drop", "junk", "digits"]))
    if action == "drop":
        del lines[i]
    elif action == "junk":
        lines[i] = data.draw(st.text(max_size=30))
    else:
        lines[i] = "".join("9" if c.isdigit() else c for c in lines[i])
    path = tmp_path / "fuzz.dbc"
    path.write_text("\n".join(lines), encoding="utf-8")
    with time_limit(20):
        try:
            load_database(path, paper)
        except DbcError as exc:
            message = str(exc)
            assert str(path) in message


@pytest.fixture(scope="module")
def a_node(paper: Scenario) -> Iterator[tuple[Node, Node]]:
    codec = FrameCodec(build_database(paper), paper)
    bus = can.Bus(interface="virtual", channel="fuzz-frames", preserve_timestamps=True)
    node = make_node("follower", 2, paper, codec, {BACKBONE: bus})
    plant_bus = can.Bus(interface="virtual", channel="fuzz-frames-plant", preserve_timestamps=True)
    plant = make_node("plant", None, paper, codec, {BACKBONE: plant_bus})
    yield node, plant
    node.shutdown()
    plant.shutdown()


def _frame(ident: int, data: bytes, ext: bool, remote: bool, err: bool) -> can.Message:
    return can.Message(
        arbitration_id=ident & (0x1FFFFFFF if ext else 0x7FF), data=b"" if remote else data,
        is_extended_id=ext, is_remote_frame=remote, is_error_frame=err,
        dlc=len(data) if not remote else 0,
    )


def _signed(ident: int, data: bytes) -> can.Message:
    """A standard data frame whose byte 0 is the E2E CRC its ID and bytes call for."""
    body = bytes(data[1:])
    return can.Message(arbitration_id=ident, data=bytes((e2e_crc(ident, body, body[0] & 0x0F),))
                       + body, is_extended_id=False)


frames = st.one_of(
    st.builds(
        _frame,
        st.one_of(st.sampled_from([0x080, 0x100, 0x101, 0x103, 0x181, 0x202, 0x302, 0x7FF]),
                  st.integers(0, 0x1FFFFFFF)),
        st.binary(max_size=8), st.booleans(), st.booleans(), st.booleans(),
    ),
    # Frames that pass their CRC (random ones almost never do), any counter and values.
    st.builds(_signed, st.sampled_from([0x100, 0x101, 0x103, 0x181, 0x183, 0x201, 0x202]),
              st.binary(min_size=2, max_size=8)),
)


def _expected_counts(node: Node, db: Database, msgs: list[can.Message]) -> dict[str, int]:
    """What ``node.handle`` must count for ``msgs``, worked out from the DBC alone.

    A frame of an ID the node does not listen to is ignored (counted unknown if the
    DBC does not name it); one it listens to is unknown if it cannot be decoded
    (extended, remote or error frame, or shorter than its message), else, if
    E2E-protected, its CRC is checked: a bad one is an E2E ERROR (and rejected), a
    good one goes through the alive-counter check (OK, REPEATED or WRONG_SEQUENCE).
    """
    known = {m.frame_id: m for m in db.messages}
    counts = {"unknown": 0, "error": 0, "checked": 0, "accepted": 0}
    for msg in msgs:
        aid = msg.arbitration_id
        if aid not in node.wanted_ids:
            counts["unknown"] += aid not in known
            continue
        m = known[aid]
        data = bytes(msg.data)
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or len(data) < m.length:
            counts["unknown"] += 1
        elif any(sig.name.endswith("_CRC") for sig in m.signals):
            if data[0] != e2e_crc(aid, data[1:], data[1] & 0x0F):
                counts["error"] += 1
            else:
                counts["checked"] += 1
                counts["accepted"] += 1
        else:
            counts["accepted"] += 1
    return counts


@FUZZ
@given(msgs=st.lists(frames, max_size=40))
def test_frames_off_the_bus_never_break_a_node(
    a_node: tuple[Node, Node], paper: Scenario, msgs: list[can.Message]
) -> None:
    """Wrong DLC, unknown IDs, garbage: counted or ignored, never raised."""
    db = build_database(paper)
    for node in a_node:
        expected = _expected_counts(node, db, msgs)
        unknown, late = node.frames_unknown, node.frames_late
        rejected = len(node.crc_rejected)
        status = node.e2e_status
        for msg in msgs:
            node.handle(msg)
        after = node.e2e_status
        assert node.frames_unknown - unknown == expected["unknown"], node.name
        assert len(node.crc_rejected) - rejected == expected["error"], node.name
        assert after["ERROR"] - status["ERROR"] == expected["error"], node.name
        checked = sum(after[s] - status[s] for s in ("OK", "REPEATED", "WRONG_SEQUENCE"))
        assert checked == expected["checked"], node.name
        assert set(after) <= {"OK", "REPEATED", "WRONG_SEQUENCE", "ERROR"}, after
        # Only a frame that decoded and passed its checks can be filed as late.
        assert 0 <= node.frames_late - late <= expected["accepted"], node.name


@FUZZ
@given(blob=st.binary(max_size=600), suffix=st.sampled_from([".log", ".asc", ".blf", ".mcap"]))
@pytest.mark.slow
def test_garbage_logs_end_in_a_clear_error_or_a_partial_result(
    tmp_path: Path, blob: bytes, suffix: str
) -> None:
    path = tmp_path / f"fuzz{suffix}"
    path.write_bytes(blob)
    with time_limit(20):
        try:
            summary = replay(path, scenario="paper", plots=False)
        except (LogFormatError, CanConsensusError) as exc:
            message = str(exc)
            assert message
            return
    # Accepted: the figures are those of every frame the reader gets out of the file
    # (at least one, or replay raises), damaged or not.
    stream = read_log(path)
    read = sum(1 for _ in stream)
    assert read >= 1
    assert summary["frames"] == read
    assert summary["damaged"] is (stream.damage is not None)


@pytest.mark.slow
def test_bad_inputs_through_the_cli_are_one_line(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.blf"
    garbage.write_bytes(b"LOGG" + bytes(200))
    bad_dbc = tmp_path / "bad.dbc"
    bad_dbc.write_text("BO_ 1 X: 9 Y\n")
    cases = [
        ["replay", str(garbage)],
        ["replay", str(tmp_path / "missing.mcap")],
        ["replay", str(tmp_path / "file.xyz")],
        ["run", "--reference", str(tmp_path / "nope.toml")],
        ["node", "follower", "9", "paper", "-i", "virtual", "-c", "x"],
        ["run", "--processes", "--bus", "timed"],
    ]
    (tmp_path / "file.xyz").write_text("x")
    for args in cases:
        proc = subprocess.run([sys.executable, "-m", "canconsensus", *args],
                              capture_output=True, text=True, timeout=120, check=False)
        assert proc.returncode != 0, args
        assert "Traceback" not in proc.stderr, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1, (args, proc.stderr)
