"""The CAN co-simulation equals the bus-free reference, value for value."""

from __future__ import annotations

import can
import pytest

from canconsensus.network.ids import SYNC_ID, message_class
from canconsensus.report.summary import summarize
from canconsensus.scenario.model import Scenario
from canconsensus.sim.buses import BusConfig
from canconsensus.sim.lockstep import run_cosim
from canconsensus.sim.reference import run_reference


@pytest.mark.parametrize("coding", ["differential", "float32", "exact"])
def test_cosim_equals_reference(paper_short: Scenario, coding: str) -> None:
    s = paper_short.with_overrides(state_coding=coding)
    ref = run_reference(s)
    co, nodes = run_cosim(s)
    assert co.trajectory.equal(ref.trajectory)
    assert co.mode == "virtual"
    for key, value in ref.counters.items():
        assert co.counters[key] == value, key
    assert co.counters["frames_missing"] == 0
    assert co.counters["frames_late"] == 0
    # The logger measures accuracy from the SENSOR frames alone: same figures.
    traffic = nodes["logger"]["traffic"]
    summary = summarize(ref)
    for key in ("final_position_error", "final_velocity_error", "rms_position_error",
                "max_position_error", "settling_time_s"):
        assert traffic[key] == summary[key], key


@pytest.mark.slow
def test_full_paper_run_matches_reference_and_reaches_consensus(paper: Scenario) -> None:
    ref = run_reference(paper)
    co, nodes = run_cosim(paper)
    assert co.trajectory.equal(ref.trajectory)
    traffic = nodes["logger"]["traffic"]
    steps = paper.n_steps + 1
    n = paper.graph.n_agents
    # Per step: SYNC, a STATE per agent, a CMD per follower, a SENSOR per point; one closing SYNC.
    assert traffic["frames"] == steps * (1 + n + (n - 1) + n) + 1
    assert traffic["by_class"]["SYNC"]["frames"] == steps + 1
    assert traffic["final_position_error"] < 2e-3


def test_quantized_states_keep_the_papers_accuracy(paper: Scenario) -> None:
    """The built-in scenario's 12-bit codewords stay within 2x of the exact-state run."""
    finite = summarize(run_reference(paper))["final_position_error"]
    exact = summarize(run_reference(paper.with_overrides(state_coding="exact")))[
        "final_position_error"
    ]
    assert finite <= 2 * exact


@pytest.mark.slow
def test_same_seed_same_frames(paper_short: Scenario) -> None:
    def frames() -> list[tuple[float, int, bytes]]:
        config = BusConfig(channel="determinism-probe")
        spy = can.Bus(interface="virtual", channel="determinism-probe", preserve_timestamps=True)
        try:
            run_cosim(paper_short, bus=config)
            out = []
            while (msg := spy.recv(0)) is not None:
                out.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))
            return out
        finally:
            spy.shutdown()

    first, second = frames(), frames()
    assert first == second
    assert first[0][1] == SYNC_ID
    assert {message_class(i) for _, i, _ in first} == {"SYNC", "STATE", "CMD", "SENSOR"}


def test_separate_plant_bus_keeps_backbone_apart(paper_short: Scenario) -> None:
    s = paper_short.with_overrides(extra={"can": {"plant_io": "separate"}})
    ref = run_reference(s)
    co, nodes = run_cosim(s)
    assert co.trajectory.equal(ref.trajectory)
    channels = nodes["logger"]["traffic"]["by_channel"]
    assert set(channels) == {"backbone", "plant"}
    by_class = nodes["logger"]["traffic"]["by_class"]
    assert (
        channels["backbone"]["frames"]
        == by_class["SYNC"]["frames"] + by_class["STATE"]["frames"]
    )
    assert channels["plant"]["frames"] == by_class["CMD"]["frames"] + by_class["SENSOR"]["frames"]


@pytest.mark.parametrize("fd", [False, True])
@pytest.mark.slow
def test_separate_plant_bus_load_is_the_busiest_bus(paper_short: Scenario, fd: bool) -> None:
    """Two buses, each with its own bitrate's worth of time: the headline load is the
    busier one's (the plant bus: a SENSOR per agent and a CMD per follower each step),
    not the two added up, and so is the peak."""
    s = paper_short.with_overrides(extra={"can": {"plant_io": "separate", "fd": fd}})
    shared = run_cosim(paper_short.with_overrides(extra={"can": {"fd": fd}}))[1]
    traffic = run_cosim(s)[1]["logger"]["traffic"]
    loads = {k: v["bus_load"] for k, v in traffic["by_channel"].items()}
    assert traffic["bus_load"] == max(loads.values()) == loads["plant"]
    assert loads["backbone"] < loads["plant"] < traffic["bus_load"] + loads["backbone"]
    assert traffic["bus_load"] < shared["logger"]["traffic"]["bus_load"]
    # each 100 ms window of the plant bus carries about its mean share
    assert loads["plant"] <= traffic["peak_bus_load"] < 1.1 * loads["plant"]


def test_missing_frames_hold_the_last_estimate(paper_short: Scenario) -> None:
    """A node that never answers: its neighbours time out, count it and go on."""
    from canconsensus.sim.nodes import controller

    class Mute(controller.FollowerNode):
        def send(self, msg: can.Message) -> None:
            if message_class(msg.arbitration_id) != "STATE":
                super().send(msg)

    original = controller.make_agent_node

    def make(agent: int, *args: object, **kwargs: object) -> controller._AgentNode:
        if agent == 2:
            return Mute(agent, *args, **kwargs)  # type: ignore[arg-type]
        return original(agent, *args, **kwargs)  # type: ignore[arg-type]

    from canconsensus.sim import lockstep as cosim

    cosim.make_agent_node = make  # type: ignore[assignment]
    try:
        co, nodes = run_cosim(paper_short)
    finally:
        cosim.make_agent_node = original  # type: ignore[assignment]
    steps = paper_short.n_steps + 1
    # Followers 1 and 3 listen to 2; the plant waits for every STATE's flag.
    assert nodes["follower_1"]["frames_missing"] == steps
    assert nodes["follower_3"]["frames_missing"] == steps
    assert nodes["plant"]["frames_missing"] == steps
    assert len(co.trajectory.t) == steps


def test_nodes_listen_to_what_the_dbc_names_them_receivers_of(paper: Scenario) -> None:
    """A node's acceptance filters are the messages the DBC lists it as a receiver of."""
    from canconsensus.network.codec import FrameCodec
    from canconsensus.network.dbc import build_database
    from canconsensus.network.ids import agent_node
    from canconsensus.sim.lockstep import make_node

    db = build_database(paper)
    codec = FrameCodec(db, paper)
    config = BusConfig("timed", bitrate=paper.bitrate).resolved(paper)
    roles = [("plant", None, "PLANT"), ("leader", None, agent_node(0))] + [
        ("follower", i, agent_node(i)) for i in range(1, paper.n_followers + 1)
    ]
    for role, agent, dbc_name in roles:
        buses = config.open_for(paper)
        try:
            node = make_node(role, agent, paper, codec, buses, clocked=True)
            listed = {m.frame_id for m in db.messages if dbc_name in m.receivers}
            assert node.wanted_ids == listed, role
            filters = buses["backbone"].filters
            assert {f["can_id"] for f in filters} == listed
        finally:
            for bus in buses.values():
                bus.shutdown()


def test_separate_plant_bus_on_the_timed_bus_equals_the_reference(paper_short: Scenario) -> None:
    """Two timed segments (backbone and plant I/O): the driver's general path."""
    s = paper_short.with_overrides(extra={"can": {"plant_io": "separate"}})
    ref = run_reference(s)
    co, nodes = run_cosim(s, bus=BusConfig("timed", bitrate=500_000))
    assert co.trajectory.equal(ref.trajectory)
    assert co.counters["overruns"] == 0
    assert set(nodes["logger"]["traffic"]["by_channel"]) == {"backbone", "plant"}


@pytest.mark.slow
@pytest.mark.parametrize("plant_io", ["shared", "separate"])
def test_timed_logger_records_every_frame_of_the_last_step(paper_short: Scenario,
                                                           plant_io: str) -> None:
    """The logger, which nobody waits on, is drained once more before a timed run ends:
    it records the frames of the last control step and the closing SYNC, as on the
    virtual bus, and its accuracy figures come from the same last step."""
    s = paper_short.with_overrides(extra={"can": {"plant_io": plant_io}})
    _, virtual = run_cosim(s)
    _, timed = run_cosim(s, bus=BusConfig("timed", bitrate=500_000))
    steps, n = s.n_steps + 1, s.graph.n_agents
    for nodes in (virtual, timed):
        traffic = nodes["logger"]["traffic"]
        assert traffic["frames"] == steps * (1 + n + (n - 1) + n) + 1
        assert traffic["by_class"]["SYNC"]["frames"] == steps + 1
    for key in ("final_position_error", "rms_position_error", "settling_time_s"):
        assert timed["logger"]["traffic"][key] == virtual["logger"]["traffic"][key], key


def test_rates_are_per_period_the_frames_fill(paper_short: Scenario) -> None:
    """Steps 0..n each open a period with their frames: the wire figures divide by n + 1
    periods, so the bus load is the per-period load of the schedule and the timed bus's own
    utilisation says the same."""
    _, nodes = run_cosim(paper_short, bus=BusConfig("timed", bitrate=500_000))
    traffic = nodes["logger"]["traffic"]
    periods = (paper_short.n_steps + 1) * paper_short.control_period_s
    assert traffic["bits_per_second"] == traffic["wire_bits"] / periods
    assert traffic["bus_load"] == pytest.approx(nodes["plant"]["timing"]["utilisation"],
                                                rel=1e-12)


def test_two_timed_segments_share_one_clock(paper_short: Scenario, tmp_path) -> None:
    """A frame a node sends on the backbone in reaction to a SENSOR frame on the plant
    segment is queued at that SENSOR frame's delivery, not at the backbone's last delivery
    (its clock stood still): before, REFRESH_3 of step 0 was delivered at 1.108 ms, before
    the SENSOR_3 it answers (1.160 ms). The logger's capture is then in time order across
    both channels, as one capture of the network would be."""
    from canconsensus.studies.replay import replay

    s = paper_short.with_overrides(duration_s=0.5, extra={"can": {"plant_io": "separate"}})
    log = tmp_path / "run.asc"  # a format that keeps no channel names
    run_cosim(s, bus=BusConfig("timed", bitrate=500_000), log_paths=[log])
    stamps = [m.timestamp for m in can.LogReader(str(log))]
    assert stamps == sorted(stamps)
    assert replay(log, scenario=s)["timestamps_backwards"] == 0


@pytest.mark.parametrize("bus", ["virtual", "timed"])
@pytest.mark.slow
def test_a_run_freezes_the_callers_heap_and_gives_it_back(paper_short: Scenario,
                                                          bus: str) -> None:
    """The run keeps what the process held out of the collector's reach while it runs, and
    leaves the collector as it found it: nothing frozen after, a caller's freeze kept."""
    import gc

    seen: list[int] = []

    def note(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            seen.append(gc.get_freeze_count())

    held = [object() for _ in range(10)]  # something of the caller's, tracked by gc
    assert gc.get_freeze_count() == 0
    gc.callbacks.append(note)
    try:
        run_cosim(paper_short, bus=BusConfig(bus))
    finally:
        gc.callbacks.remove(note)
    assert gc.get_freeze_count() == 0
    assert max(seen, default=0) > 0  # the collections while it drove saw a frozen heap
    gc.freeze()  # a caller's own freeze stays its own
    try:
        count = gc.get_freeze_count()
        run_cosim(paper_short, bus=BusConfig(bus))
        assert gc.get_freeze_count() >= count
    finally:
        gc.unfreeze()
    assert held


def test_pending_keys_name_class_agent_and_step_apart() -> None:
    """A node files each frame under ``step << SLOT_BITS | slot``: every (class, agent) has
    its own slot below SLOT_BITS, so no two frames of different class, agent or step share
    a key, and drop_step(n) forgets exactly the steps up to n."""
    from canconsensus.network.ids import MessageClass
    from canconsensus.sim.nodes.base import SLOT_BITS, slot_of

    kinds = (MessageClass.SYNC, MessageClass.STATE, MessageClass.REFRESH, MessageClass.CMD,
             MessageClass.SENSOR)
    slots = {slot_of(kind, agent) for kind in kinds for agent in range(256)}
    assert len(slots) == len(kinds) * 256
    assert min(slots) > 0
    assert max(slots) < 1 << SLOT_BITS
    for bad in (-1, 256):
        with pytest.raises(ValueError, match="out of range"):
            slot_of(MessageClass.STATE, bad)


def test_node_files_takes_and_drops_by_step(paper: Scenario) -> None:
    """take(), has(), filed_steps() and drop_step() on a real node's table."""
    from canconsensus.network.codec import FrameCodec
    from canconsensus.network.dbc import build_database
    from canconsensus.network.ids import MessageClass
    from canconsensus.sim.nodes.base import SLOT_BITS, slot_of
    from canconsensus.sim.nodes.plant import PlantNode

    bus = can.Bus(interface="virtual", channel="pending-keys", receive_own_messages=False)
    try:
        node = PlantNode(paper, FrameCodec(build_database(paper), paper), {"backbone": bus})
        cmd = slot_of(MessageClass.CMD, 1)
        for step in (3, 4, 5):
            node._pending[(step << SLOT_BITS) | cmd] = {"Q": step}
        node._pending[(4 << SLOT_BITS) | slot_of(MessageClass.STATE, 2)] = {"POS": 0}
        assert node.filed_steps(cmd) == [3, 4, 5]
        assert node.has(MessageClass.CMD, 1, 4)
        assert not node.has(MessageClass.CMD, 2, 4)
        assert node.take(MessageClass.CMD, 1, 5) == {"Q": 5}
        assert node.take(MessageClass.CMD, 1, 5) is None
        node.drop_step(4)
        assert node._pending == {}
    finally:
        bus.shutdown()


def test_separate_plant_bus_windows_per_bus_add_up(paper_short: Scenario) -> None:
    """The bus load figure of a two-bus run draws each bus: the run's windows by class,
    grouped by the bus each class goes on, add up to the windows of all its frames."""
    from canconsensus.api import _bits_by_bus

    s = paper_short.with_overrides(extra={"can": {"plant_io": "separate"}})
    _, nodes = run_cosim(s)
    by_class = nodes["logger"]["windowed_bits"]
    by_bus = _bits_by_bus(s, by_class)
    assert by_bus is not None
    assert set(by_bus) == {"backbone", "plant"}
    totals = [sum(col) for col in zip(*by_class.values(), strict=True)]
    assert [a + b for a, b in zip(by_bus["backbone"], by_bus["plant"], strict=True)] == totals
    assert _bits_by_bus(paper_short, by_class) is None  # one bus: one line, as before
