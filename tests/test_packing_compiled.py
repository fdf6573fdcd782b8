"""The compiled per-message pack and unpack (network.packing.SignalPacking) against cantools, over
every message of the paper, CAN FD and SecOC DBCs, and the codec's whole frames against
cantools' decode of them."""

from __future__ import annotations

import random

import pytest

from canconsensus.network.codec import FrameCodec
from canconsensus.network.dbc import build_database
from canconsensus.scenario.model import Scenario, load_scenario

VARIANTS = {
    "paper": {},
    "paper_e2e": {"extra": {"protection": {"e2e": True}}},
    "fd": {"extra": {"can": {"fd": True, "data_bitrate": 2_000_000}}},
    "secoc": {"extra": {"can": {"fd": True}, "protection": {"secoc": True, "e2e": True}}},
    "exact": {"state_coding": "exact"},
}


@pytest.fixture(params=sorted(VARIANTS), scope="module")
def scenario(request: pytest.FixtureRequest) -> Scenario:
    return load_scenario("paper").with_overrides(**VARIANTS[request.param])


def test_compiled_packing_is_cantools_byte_for_byte(scenario: Scenario) -> None:
    """The hand packing of plain integer signals is cantools' encode and decode, exactly,
    on random values and random bytes of every message."""
    db = build_database(scenario)
    codec = FrameCodec(db, scenario)
    rnd = random.Random(11)
    for m in db.messages:
        packing = codec._packing[m.frame_id]  # every generated message is packed by hand
        short = {sig.name: sig.name[len(m.name) + 1:] for sig in m.signals}
        for _ in range(200):
            values = {}
            for sig in m.signals:
                half = 1 << (sig.length - 1)
                values[sig.name] = (rnd.randint(-half, half - 1) if sig.is_signed
                                    else rnd.randint(0, (1 << sig.length) - 1))
            theirs = m.encode(values, scaling=False, padding=False, strict=False)
            assert packing.pack({short[k]: v for k, v in values.items()}) == theirs, m.name
            data = bytes(rnd.getrandbits(8) for _ in range(m.length + rnd.randint(0, 2)))
            decoded = m.decode(data, decode_choices=False, scaling=False)
            ours = packing.unpack(data)
            assert ours == {short[k]: v for k, v in decoded.items()}, m.name
            assert list(ours) == [short[s.name] for s in m.signals]  # signal order kept


def test_codec_frames_decode_as_cantools_reads_them(scenario: Scenario) -> None:
    db = build_database(scenario)
    codec = FrameCodec(db, scenario)
    frames = [codec.sync(7, 3, 0.0), codec.sensor(2, 7, -12345, 678, 0.0),
              codec.refresh(1, 7, 99999, -4321, 0.0)]
    if scenario.state_coding != "float32":
        frames += [codec.state(1, 7, 3, 5, -6, True, 0.0), codec.cmd(2, 7, 3, -4, False, 0.0)]
    for msg in frames:
        m = db.get_message_by_frame_id(msg.arbitration_id)
        theirs = m.decode(bytes(msg.data), decode_choices=False, scaling=False)
        decoded = codec._decode(codec._by_id[msg.arbitration_id], msg.arbitration_id,
                                bytes(msg.data))
        assert decoded is not None
        assert decoded.values == {k[len(m.name) + 1:]: v for k, v in theirs.items()}
        assert decoded.crc_ok in (None, True)
