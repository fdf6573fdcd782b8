"""A rogue node on the bus (spoofed frames, replay, masquerade) and SecOC against it.

Short runs of the paper scenario (4 s, the attack at 2 s): the damage without SecOC must
be visible, and with SecOC no forged or replayed frame is acted on and the run is the
attack-free run, figure for figure.
"""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from canconsensus.cli.main import main
from canconsensus.consensus.roles import sending_nodes
from canconsensus.errors import CanConsensusError, ScenarioError
from canconsensus.network.keys import generate_keys
from canconsensus.report.summary import summarize
from canconsensus.scenario.model import Scenario, load_scenario
from canconsensus.sim.buses import BusConfig
from canconsensus.sim.lockstep import run_cosim

DURATION = 4.0
KEYS = generate_keys(sending_nodes(4), random.Random(7).randbytes).keys_for(sending_nodes(4))


def scenario(attacks: dict[str, Any] | None = None, *, secoc: bool = False) -> Scenario:
    extra: dict[str, Any] = {"seed": 1, "attacks": attacks or {}}
    if secoc:
        extra["can"] = {"fd": True}
        extra["protection"] = {"secoc": {"mac_bits": 24, "freshness_bits": 8}}
    return load_scenario("paper").with_overrides(duration_s=DURATION, extra=extra)


def figures(sc: Scenario, bus: BusConfig | None = None) -> dict[str, Any]:
    sim, nodes = run_cosim(sc, bus=bus, keys=KEYS if sc.secoc else None)
    out = summarize(sim)
    out["traffic"] = nodes["logger"]["traffic"]
    out["x1"] = sim.trajectory.x1
    return out


@pytest.fixture(scope="module")
def clean() -> dict[str, Any]:
    return figures(scenario())


@pytest.fixture(scope="module")
def clean_secoc() -> dict[str, Any]:
    return figures(scenario(secoc=True))


SPOOFS = [("CMD", "follower_2"), ("STATE", "follower_1"), ("SENSOR", "follower_2"),
          ("SYNC", "plant"), ("REFRESH", "follower_1")]


@pytest.mark.slow
@pytest.mark.parametrize(("cls", "node"), SPOOFS)
def test_a_spoofed_class_does_damage_and_secoc_stops_it(
    cls: str, node: str, clean: dict[str, Any], clean_secoc: dict[str, Any]
) -> None:
    attack = {"spoof": [{"class": cls, "node": node, "start_s": 2.0, "duration_s": 0.5}]}
    hit = figures(scenario(attack))
    assert hit["attack_frames_sent"] == 50
    assert hit["attack_frames_accepted"] > 0
    # the hanging points move otherwise than in the attack-free run
    assert abs(hit["x1"] - clean["x1"]).max() > 1e-3
    guarded = figures(scenario(attack, secoc=True))
    assert guarded["attack_frames_sent"] == 50
    assert guarded["attack_frames_accepted"] == 0
    assert guarded["attack_frames_rejected"] == 50
    assert set(guarded["secoc_rejected"]) == {"BAD_MAC"}  # each receiver rejects each frame
    assert guarded["secoc_rejected"]["BAD_MAC"] >= 50
    # as if nothing had been sent: the attack-free run, bit for bit
    assert guarded["x1"].tobytes() == clean_secoc["x1"].tobytes()


@pytest.mark.slow
def test_replayed_frames_are_acted_on_without_secoc_and_stale_with_it(
    clean_secoc: dict[str, Any],
) -> None:
    # 0.64 s later = 64 steps, a multiple of the 4-bit counter's 16: the counters fit
    attack = {"replay": [{"start_s": 1.0, "duration_s": 0.5, "at_s": 1.64}]}
    hit = figures(scenario(attack))
    assert hit["attack_frames_sent"] > 0
    assert hit["attack_frames_accepted"] > 0
    guarded = figures(scenario(attack, secoc=True))
    assert guarded["attack_frames_accepted"] == 0
    assert set(guarded["secoc_rejected"]) <= {"STALE", "BAD_MAC", "REPLAYED"}
    assert sum(guarded["secoc_rejected"].values()) >= guarded["attack_frames_sent"]
    assert guarded["x1"].tobytes() == clean_secoc["x1"].tobytes()


@pytest.mark.slow
def test_masquerade_after_bus_off_is_detected_and_rejected_with_secoc() -> None:
    timed = BusConfig("timed", bitrate=500_000)
    attack = {"masquerade": [{"node": "follower_2", "start_s": 2.0}]}
    hit = figures(scenario(attack), timed)
    assert hit["attack_frames_accepted"] > 0
    guarded = figures(scenario(attack, secoc=True), timed)
    assert guarded["attack_frames_sent"] > 0
    assert guarded["attack_frames_accepted"] == 0
    assert guarded["secoc_rejected"].get("BAD_MAC", 0) >= guarded["attack_frames_sent"]
    # the victim is off the bus: the others time out on it and hold speed, as when lost
    assert guarded["safe_mode_steps"] > 0 or guarded["frames_missing"] > 0


def test_a_masquerade_needs_the_timed_bus() -> None:
    with pytest.raises(CanConsensusError, match="needs the timed bus"):
        run_cosim(scenario({"masquerade": [{"node": "follower_2", "start_s": 1.0}]}))


def test_attacks_are_deterministic(tmp_path: Path) -> None:
    args = ["run", "paper", "--duration", "2", "--seed", "1", "--no-plots",
            "--spoof", "STATE:follower_1@1+0.3", "--log-format", "log"]
    for name in ("a", "b"):
        assert main([*args, "--out", str(tmp_path / name)]) == 0
    for f in ("run.log", "trajectory.csv"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()


def test_the_attackers_frames_are_logged_and_no_key_is_written(tmp_path: Path,
                                                               capsys: Any) -> None:
    keys = tmp_path / "k.toml"
    assert main(["keys", "paper", "-o", str(keys)]) == 0
    out = tmp_path / "run"
    assert main(["run", "paper", "--duration", "2", "--seed", "1", "--no-plots",
                 "--spoof", "CMD:follower_2@1+0.2", "--secoc", "--keys", str(keys),
                 "--out", str(out)]) == 0
    line = capsys.readouterr().out
    assert "[virtual, CAN FD, SecOC]" in line
    assert "20 frames sent, 0 accepted" in line
    summary = json.loads((out / "summary.json").read_text("utf-8"))
    assert summary["attack_frames_rejected"] == 20
    with (out / "run.mcap").open("rb") as f:
        reader = make_reader(f)
        topics = [c.topic for c in reader.get_summary().channels.values()]
        attacks = [m for _, ch, m in reader.iter_messages() if ch.topic == "/can/attacks"]
    assert "/can/attacks" in topics
    assert len(attacks) == 20
    secret = keys.read_text("utf-8")
    hexes = [line.split('"')[1] for line in secret.splitlines() if line.count('"') == 2
             and len(line.split('"')[1]) == 32]
    assert len(hexes) == 5
    for path in out.iterdir():
        blob = path.read_bytes()
        for h in hexes:
            assert h.encode() not in blob, path
            assert bytes.fromhex(h) not in blob, path


@pytest.mark.parametrize(("argv", "message"), [
    (["--spoof", "CMD"], "expected CLASS:NODE@START+DURATION"),
    (["--spoof", "XYZ:follower_2@1+1"], "attacks.spoof[0].class of paper.toml): must be one of"),
    (["--spoof", "CMD:leader@1+1"], "CMD frames are sent under the ID of"),
    (["--spoof", "CMD:follower_2@1+1:wild"], "strategy of paper.toml): must be one of"),
    (["--replay-attack", "5+1"], "expected START+DURATION@AT"),
    (["--replay-attack", "5+1@5.5"], "at_s must be >= start_s + duration_s"),
    (["--masquerade", "leader@1"], "must be a follower"),
    (["--masquerade", "follower_1@1"], "needs the timed bus"),
    (["--secoc"], "SecOC needs the nodes' keys: --keys FILE"),
    (["--secoc", "--keys", "/nonexistent/k.toml"], "k.toml"),
])
def test_bad_attack_and_secoc_input_is_one_line(argv: list[str], message: str, tmp_path: Path,
                                                capsys: Any) -> None:
    try:
        code = main(["run", "paper", "--duration", "0.5", "--no-plots", "--out",
                     str(tmp_path / "o"), *argv])
    except SystemExit as exc:  # a usage error (argparse): exit 2
        code = int(str(exc.code))
    err = capsys.readouterr().err
    assert code in (1, 2)
    assert message in err
    assert err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_a_key_file_without_a_nodes_key_is_one_line(tmp_path: Path, capsys: Any) -> None:
    path = tmp_path / "k.toml"
    assert main(["keys", "paper", "-o", str(path)]) == 0
    text = path.read_text("utf-8")
    path.write_text("\n".join(ln for ln in text.splitlines() if not ln.startswith("plant")),
                    encoding="utf-8")
    path.chmod(0o600)
    capsys.readouterr()
    code = main(["run", "paper", "--duration", "0.5", "--no-plots", "--secoc", "--keys",
                 str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 1
    assert "plant" in err
    assert err.count("\n") == 1


def test_secoc_in_a_scenario_needs_can_fd() -> None:
    with pytest.raises(ScenarioError, match=r"protection\.secoc: needs can\.fd = true"):
        load_scenario("paper").with_overrides(extra={"protection": {"secoc": True}})


@pytest.mark.parametrize("followers", [14, 15, 30])
@pytest.mark.slow
def test_secoc_numbers_every_frame_of_the_plants_step(followers: int) -> None:
    """The plant sends a SYNC and a SENSOR per agent each step: past 14 followers that is more
    than 16 frames, and a 4-bit frame counter in the freshness value ran out at step 0."""
    from canconsensus.scenario.model import with_followers

    base = load_scenario("paper").with_overrides(zoom=False, duration_s=0.2, extra={
        "can": {"fd": True}, "protection": {"secoc": {"mac_bits": 24, "freshness_bits": 8}}})
    sc = with_followers(base, followers)
    assert sc.secoc is not None
    assert 2 ** sc.secoc.counter_bits >= followers + 2
    nodes = sending_nodes(sc.graph.n_agents)
    keys = generate_keys(nodes, random.Random(7).randbytes).keys_for(nodes)
    sim, results = run_cosim(sc, keys=keys)
    assert sim.trajectory.equal(run_cosim(sc.with_overrides(extra={
        "protection": {"secoc": False}}))[0].trajectory)
    for name, result in results.items():
        assert not sum(result.get("secoc_rejected", {}).values()), name


@pytest.mark.parametrize(("followers", "freshness", "least"), [(3, 5, 6), (63, 8, 9)])
def test_secoc_freshness_too_short_for_the_counter_is_named(
    followers: int, freshness: int, least: int
) -> None:
    from canconsensus.scenario.model import with_followers

    base = load_scenario("paper").with_overrides(zoom=False, extra={"can": {"fd": True}})
    with pytest.raises(ScenarioError, match=(
            rf"protection\.secoc\.freshness_bits: {freshness} bits .* at least {least}")):
        with_followers(base.with_overrides(extra={"protection": {"secoc": {
            "mac_bits": 24, "freshness_bits": freshness}}}), followers)
