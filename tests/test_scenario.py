"""Tests for canconsensus.scenario: TOML scenarios, validation and the built-ins."""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from canconsensus.errors import ScenarioError
from canconsensus.scenario import sections
from canconsensus.scenario.model import BUILTIN_SCENARIOS, Scenario, load_scenario

PAPER_TEXT = (
    resources.files("canconsensus.scenario.builtin").joinpath("paper.toml").read_text("utf-8")
)


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load_scenario("paper")


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def edited(old: str, new: str) -> str:
    assert old in PAPER_TEXT, old
    return PAPER_TEXT.replace(old, new, 1)


def scenario_error(path: Path | str) -> str:
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(path))
    return str(info.value)


# --------------------------------------------------------------------------- built-ins


@pytest.mark.parametrize("name", BUILTIN_SCENARIOS)
def test_builtins_load(name: str) -> None:
    s = load_scenario(name)
    assert s.name == name
    assert s.source == f"{name}.toml"
    assert s.n_followers == len(s.positions) == len(s.velocities)
    assert len(s.points) == s.n_followers + 1
    assert s.n_steps == round(s.duration_s / s.control_period_s)


def test_builtin_names() -> None:
    assert set(BUILTIN_SCENARIOS) == {"paper", "single"}


def test_paper_scenario_values(paper: Scenario) -> None:
    assert paper.leader_velocity == 1.0  # the brief's reading of the paper's slip x20(0) = 5
    assert paper.leader_position == 0.0
    assert paper.quantizer_kind == "adaptive"
    assert paper.quantizer_params["omega"] == 0.84
    assert paper.quantizer_params["d"] == 0.02
    assert paper.quantizer_params["delta"] == 0.2
    assert paper.quantizer_params["u_th"] == 14.0
    assert paper.quantizer_params["M"] == 1600.0
    assert paper.positions == (-1.0, 2.0, 1.0)
    assert paper.velocities == (1.2, 1.0, 1.2)
    assert paper.eps == 2.0
    assert paper.k0 == 1.0
    assert paper.zoom_enabled
    np.testing.assert_array_equal(
        paper.graph.lbar(), [[2.0, -1.0, 0.0], [-1.0, 2.0, -1.0], [0.0, -1.0, 2.0]]
    )
    assert paper.psi == pytest.approx(2.46, abs=0.02)
    assert paper.pi == pytest.approx(0.757, abs=0.005)


def test_single_scenario_values() -> None:
    s = load_scenario("single")
    assert s.n_followers == 1
    assert s.positions == (-1.0,)
    assert s.velocities == (1.2,)
    assert s.leader_velocity == 1.0


def test_make_quantizer_and_zoom(paper: Scenario) -> None:
    q = paper.make_quantizer()
    assert q.name == "adaptive"
    assert q.bits == 12
    z = paper.make_zoom()
    assert z.enabled
    assert z.pi == paper.pi
    assert z.psi == paper.psi
    assert z.period == paper.control_period_s


# --------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("name", BUILTIN_SCENARIOS)
def test_to_toml_round_trip(name: str) -> None:
    s = load_scenario(name)
    text = s.to_toml()
    again = Scenario.from_dict(tomllib.loads(text), "dumped.toml")
    assert again.data == s.data
    assert again.to_toml() == text


def test_to_toml_round_trip_through_file(tmp_path: Path, paper: Scenario) -> None:
    path = write(tmp_path, "dumped.toml", paper.to_toml())
    again = load_scenario(path)
    assert again.data == paper.data
    assert again.source == str(path)


def test_to_toml_round_trip_with_overrides(paper: Scenario) -> None:
    s = paper.with_overrides(
        quantizer="dynamic-uniform",
        zoom=False,
        duration_s=5.0,
        state_coding="float32",
        extra={"description": 'quote " and \\ backslash', "plant": {"mass": 2500.0}},
    )
    again = Scenario.from_dict(tomllib.loads(s.to_toml()), "x.toml")
    assert again.data == s.data
    assert again.data["description"] == 'quote " and \\ backslash'


def test_with_overrides(paper: Scenario) -> None:
    s = paper.with_overrides(quantizer="dynamic-uniform", zoom=False, duration_s=5.0)
    assert s.quantizer_kind == "dynamic-uniform"
    assert not s.zoom_enabled
    assert s.duration_s == 5.0
    assert s.n_steps == 500
    # The original is untouched.
    assert paper.quantizer_kind == "adaptive"
    assert paper.zoom_enabled
    assert paper.duration_s == 30.0
    z = s.make_zoom()
    assert not z.enabled


def test_with_overrides_validates(paper: Scenario) -> None:
    with pytest.raises(ScenarioError, match="quantizer"):
        paper.with_overrides(quantizer="cubic")
    with pytest.raises(ScenarioError, match="duration_s"):
        paper.with_overrides(duration_s=-1.0)


def test_from_dict_minimal_uses_defaults() -> None:
    s = Scenario.from_dict(
        {
            "graph": {"followers": 1, "edges": [[0, 1]]},
            "initial": {
                "leader_position": 0.0,
                "leader_velocity": 1.0,
                "positions": [0.5],
                "velocities": [0.0],
            },
        },
        "mini.toml",
    )
    assert s.quantizer_kind == "adaptive"
    assert s.quantizer_params["omega"] == 0.84
    assert s.duration_s == 30.0


MINIMAL = {
    "graph": {"followers": 1, "edges": [[0, 1]]},
    "initial": {"leader_position": 0.0, "leader_velocity": 1.0, "positions": [0.5],
                "velocities": [0.0]},
}

# What the minimal scenario wrote when the defaults were a hand-kept dict: the defaults
# derived from the sections' dataclasses must write the same, byte for byte.
MINIMAL_TOML = """\
name = "unnamed"
description = ""
duration_s = 30.0
control_period_s = 0.01
seed = 0

[quantizer]
kind = "adaptive"
d = 0.02
delta = 0.2
u_th = 14.0
omega = 0.84
M = 1600.0

[zoom]
enabled = true
k0 = 1.0
eps = 2.0
theta = 3.0
zoom_out_steps = 1

[states]
coding = "differential"
position_bits = 12
velocity_bits = 12
position_step = 0.001
velocity_step = 0.001
event_triggered = false
heartbeat_steps = 10

[sensor]
position_resolution = 1e-06
velocity_resolution = 1e-06
position_bits = 32
velocity_bits = 24

[plant]
mass = 3000.0
friction = 0.15
normal_force = 2000.0
g = 9.81
force_max = 75000.0

[can]
bitrate = 500000
plant_io = "shared"
fd = false
data_bitrate = 2000000
brs = true

[metrics]
settling_tolerance = 0.01

[protection]
e2e = false
refresh_steps = 0
timeout_steps = 3
secoc = false

[faults]
loss = 0.0
loss_sync = 0.0
loss_state = 0.0
loss_cmd = 0.0
loss_sensor = 0.0
burst_length = 1
corrupt = 0.0
corrupt_bits = 1
silent = []
babble = []
bus_off = []
delay_s = 0.0
jitter_s = 0.0

[attacks]
spoof = []
replay = []
masquerade = []

[graph]
followers = 1
edges = [[0, 1]]

[initial]
leader_position = 0.0
leader_velocity = 1.0
positions = [0.5]
velocities = [0.0]
"""


def test_minimal_scenario_writes_the_defaults_in_field_order() -> None:
    assert Scenario.from_dict(MINIMAL, "mini.toml").to_toml() == MINIMAL_TOML


@pytest.mark.parametrize(
    ("section", "allowed"),
    [
        ("", "name, description, duration_s, control_period_s, seed, graph, initial, quantizer, "
             "zoom, states, sensor, plant, can, metrics, protection, faults, attacks"),
        ("quantizer", "kind, d, delta, rho, u_th, omega, M"),
        ("zoom", "enabled, k0, eps, theta, psi, pi, zoom_out_steps"),
        ("plant", "mass, friction, normal_force, g, force_max, points"),
    ],
)
def test_unknown_key_lists_the_fields_in_order(section: str, allowed: str) -> None:
    raw = copy.deepcopy(MINIMAL)
    if section:
        raw[section] = {"foo": 1}
    else:
        raw["foo"] = 1  # type: ignore[assignment]
    where = f"{section}.foo" if section else "foo"
    with pytest.raises(ScenarioError) as info:
        Scenario.from_dict(raw, "x.toml")
    assert str(info.value) == f"x.toml: {where}: unknown key (expected one of: {allowed})"


def test_key_tables_are_derived_from_the_section_dataclasses() -> None:
    assert list(sections.KEYS) == ["", *(f.name for f in dataclasses.fields(sections.ScenarioFile)
                                         if f.name in sections.SECTIONS)]
    for name, cls in sections.SECTIONS.items():
        assert dataclasses.fields(cls)  # a dataclass, frozen
        assert cls.__dataclass_params__.frozen  # type: ignore[attr-defined]
        assert sections.KEYS[name] == tuple(f.name for f in dataclasses.fields(cls))
    # a section's defaults are its default instance's values (optional fields left out)
    can = sections.defaults(sections.CanSection)
    assert can == {"bitrate": 500000, "plant_io": "shared", "fd": False,
                   "data_bitrate": 2_000_000, "brs": True}
    assert sections.CanSection(**can) == sections.CanSection()
    assert "rho" not in sections.defaults(sections.QuantizerSection)
    assert "graph" not in sections.defaults()  # required: no default
    # fresh lists each time: a scenario's data never shares the defaults' lists
    assert sections.defaults()["faults"]["silent"] is not sections.defaults()["faults"]["silent"]


def test_from_dict_does_not_mutate_input() -> None:
    raw = tomllib.loads(PAPER_TEXT)
    before = copy.deepcopy(raw)
    Scenario.from_dict(raw, "paper.toml")
    assert raw == before


def test_rho_replaces_delta() -> None:
    raw = tomllib.loads(PAPER_TEXT)
    del raw["quantizer"]["delta"]
    raw["quantizer"]["rho"] = 2.0 / 3.0
    s = Scenario.from_dict(raw, "rho.toml")
    assert s.make_quantizer().delta == pytest.approx(0.2)  # type: ignore[attr-defined]


def test_derived_omega_option() -> None:
    raw = tomllib.loads(PAPER_TEXT)
    raw["quantizer"]["omega"] = "derived"
    raw["zoom"]["enabled"] = False
    s = Scenario.from_dict(raw, "derived.toml")
    assert s.make_quantizer_omega() == pytest.approx(1.73, abs=0.01)
    assert s.make_quantizer().omega == pytest.approx(1.73, abs=0.01)  # type: ignore[attr-defined]


def test_derived_omega_with_zooming_is_infeasible_on_the_paper_graph() -> None:
    # phi_max grows with omega: with omega = 1.73 the design gives pi > 1 (R2 not inside R1),
    # which the scenario reports against the zoom section and names M.
    raw = tomllib.loads(PAPER_TEXT)
    raw["quantizer"]["omega"] = "derived"
    with pytest.raises(ScenarioError) as info:
        Scenario.from_dict(raw, "derived.toml")
    assert str(info.value).startswith("derived.toml: zoom: M: ")


# --------------------------------------------------------------------------- errors


def test_unknown_key(tmp_path: Path) -> None:
    path = write(tmp_path, "unknown.toml", edited("M = 1600.0", "M = 1600.0\nfoo = 1"))
    message = scenario_error(path)
    assert message.startswith(f"{path}: quantizer.foo: ")
    assert "unknown" in message


def test_unknown_top_level_key(tmp_path: Path) -> None:
    path = write(tmp_path, "top.toml", "colour = 'red'\n" + PAPER_TEXT)
    assert scenario_error(path).startswith(f"{path}: colour: ")


def test_unknown_section(tmp_path: Path) -> None:
    path = write(tmp_path, "section.toml", PAPER_TEXT + "\n[extras]\nx = 1\n")
    assert scenario_error(path).startswith(f"{path}: extras: ")


def test_wrong_type(tmp_path: Path) -> None:
    path = write(tmp_path, "type.toml", edited("duration_s = 30.0", 'duration_s = "x"'))
    message = scenario_error(path)
    assert message.startswith(f"{path}: duration_s: ")
    assert "'x'" in message


def test_bool_is_not_a_number(tmp_path: Path) -> None:
    path = write(tmp_path, "bool.toml", edited("duration_s = 30.0", "duration_s = true"))
    assert scenario_error(path).startswith(f"{path}: duration_s: ")


def test_out_of_range_delta(tmp_path: Path) -> None:
    path = write(tmp_path, "delta.toml", edited("delta = 0.2", "delta = 1.5"))
    message = scenario_error(path)
    assert message.startswith(f"{path}: ")
    assert "quantizer" in message
    assert "delta" in message
    assert "1.5" in message


def test_wrong_list_length(tmp_path: Path) -> None:
    path = write(
        tmp_path, "len.toml", edited("positions = [-1.0, 2.0, 1.0]", "positions = [-1.0, 2.0]")
    )
    message = scenario_error(path)
    assert message.startswith(f"{path}: initial.positions: ")
    assert "3" in message


def test_non_numeric_list_entry(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        "entry.toml",
        edited("velocities = [1.2, 1.0, 1.2]", 'velocities = [1.2, "fast", 1.2]'),
    )
    assert scenario_error(path).startswith(f"{path}: initial.velocities: ")


def test_invalid_toml_syntax(tmp_path: Path) -> None:
    path = write(tmp_path, "broken.toml", edited("[graph]", "[graph"))
    message = scenario_error(path)
    assert "broken.toml" in message
    assert message.startswith(f"{path}: ")
    assert "TOML" in message


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nowhere.toml"
    message = scenario_error(path)
    assert message.startswith(f"{path}: ")
    assert "nowhere.toml" in message


def test_missing_builtin_name_lists_builtins() -> None:
    message = scenario_error("papr")
    assert message.startswith("papr: ")
    assert "paper" in message
    assert "single" in message


def test_missing_required_key(tmp_path: Path) -> None:
    path = write(tmp_path, "missing.toml", edited("leader_velocity = 1.0", ""))
    message = scenario_error(path)
    assert message.startswith(f"{path}: initial.leader_velocity: ")
    assert "missing" in message


def test_bad_graph_names_graph_edges(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        "graph.toml",
        edited(
            "edges = [[0, 1], [0, 3], [1, 2], [2, 1], [2, 3], [3, 2]]",
            "edges = [[0, 1], [1, 2], [2, 1]]",
        ),
    )
    message = scenario_error(path)
    assert message.startswith(f"{path}: graph.edges: ")
    assert "3" in message


def test_unknown_quantizer_kind(tmp_path: Path) -> None:
    path = write(tmp_path, "kind.toml", edited('kind = "adaptive"', 'kind = "cubic"'))
    message = scenario_error(path)
    assert message.startswith(f"{path}: quantizer.kind: ")
    assert "cubic" in message


@pytest.mark.parametrize(("line", "replacement", "key"), [
    ("omega = 0.84", "omega = []", "omega"),  # found by test_fuzz on the compiled install
    ("M = 1600.0", 'M = "x"', "M"),
])
def test_quantizer_parameters_must_be_numbers(tmp_path: Path, line: str, replacement: str,
                                              key: str) -> None:
    """The compiled quantizers take typed parameters: a list or a string reached them as a
    TypeError (an internal error); the scenario names the key instead, on both paths."""
    path = write(tmp_path, "q.toml", edited(line, replacement))
    assert scenario_error(path).startswith(f"{path}: quantizer.{key}: must be a number, got ")


def test_bad_zoom_pi(tmp_path: Path) -> None:
    path = write(tmp_path, "pi.toml", edited("theta = 3.0", "theta = 3.0\npi = 1.2"))
    assert scenario_error(path).startswith(f"{path}: zoom.pi: ")


def test_bad_plant_parameter(tmp_path: Path) -> None:
    path = write(tmp_path, "plant.toml", edited("mass = 3000.0", "mass = -1.0"))
    message = scenario_error(path)
    assert message.startswith(f"{path}: plant")
    assert "mass" in message


def test_period_longer_than_duration(tmp_path: Path) -> None:
    text = edited("control_period_s = 0.01", "control_period_s = 60.0")
    path = write(tmp_path, "period.toml", text)
    assert scenario_error(path).startswith(f"{path}: control_period_s: ")


def test_scenario_error_is_value_error() -> None:
    assert issubclass(ScenarioError, ValueError)


def test_from_dict_error_uses_given_source() -> None:
    raw = tomllib.loads(PAPER_TEXT)
    raw["quantizer"]["delta"] = 1.5
    with pytest.raises(ScenarioError) as info:
        Scenario.from_dict(raw, "my-source")
    assert str(info.value).startswith("my-source: quantizer")
