"""A run's result from its nodes' results: the trajectory and the counters.

What each node recorded of its own quantities is put together after the run; no node
ever reads another node's objects while the run goes on.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from canconsensus.consensus.metrics import spread
from canconsensus.consensus.roles import Role, node_name
from canconsensus.consensus.trajectory import Trajectory
from canconsensus.scenario.model import Scenario
from canconsensus.sim.reference import SimResult

__all__ = ["assemble", "fault_counters", "jitter_summary"]


def assemble(scenario: Scenario, results: Mapping[str, Mapping[str, Any]], mode: str) -> SimResult:
    """The run's trajectory from what each node recorded of its own quantities."""
    plant = results["plant"]
    steps = len(plant["t"])
    n_agents = scenario.graph.n_agents
    traj = Trajectory.empty(steps, n_agents)
    traj.t[:] = plant["t"]
    traj.k[:] = plant["k"]
    traj.beta[:] = plant["beta"]
    traj.phase[:] = plant["phase"]
    traj.x1[:] = plant["x1"]
    traj.x2[:] = plant["x2"]
    traj.m1[:] = plant["m1"]
    traj.m2[:] = plant["m2"]
    traj.qu[:] = plant["qu"]
    for i in range(1, n_agents):
        u = results[node_name(Role.FOLLOWER, i)]["u"]
        traj.u[: len(u), i] = u
    agents = [results[Role.LEADER]] + [
        results[node_name(Role.FOLLOWER, i)] for i in range(1, n_agents)
    ]
    counters: dict[str, Any] = {
        "saturated_steps": int(plant.get("saturated_steps", 0)),
        "state_saturations": sum(int(a["state_saturations"]) for a in agents),
        "states_suppressed": sum(int(a["states_suppressed"]) for a in agents),
        "input_saturations": sum(int(a.get("input_saturations", 0)) for a in agents),
        "force_limited_steps": int(plant["force_limited_steps"]),
        "sensor_clamped": int(plant["sensor_clamped"]),
        "frames_missing": sum(int(r["frames_missing"]) for r in results.values()),
        "frames_late": sum(int(r["frames_late"]) for r in results.values()),
        "late_frames_used": sum(int(r.get("late_frames_used", 0)) for r in results.values()),
        "overruns": int(plant.get("overruns", 0)),
    }
    if "timing" in plant:
        counters["timing"] = plant["timing"]
    counters.update(fault_counters(scenario, results))
    if scenario.secoc is not None:
        rejected: dict[str, int] = {}
        for r in results.values():
            for status, n in r.get("secoc_rejected", {}).items():
                rejected[status] = rejected.get(status, 0) + int(n)
        counters["secoc_rejected"] = dict(sorted(rejected.items()))
    if scenario.attacks.active:
        counters.update(attack_counters(scenario, results, traj))
    return SimResult(scenario, mode, traj, counters)


def attack_counters(
    scenario: Scenario, results: Mapping[str, Mapping[str, Any]], traj: Trajectory
) -> dict[str, Any]:
    """What the attacker sent, what the nodes acted on, and the damage while it lasted.

    A forged or replayed frame is accepted when some node filed it (at the step it was
    sent in or later: a replayed frame's original was filed before) and acted on it.
    """
    attacker = results.get("attacker", {})
    forged = [(int(aid), bytes.fromhex(data) if isinstance(data, str) else bytes(data),
               int(n)) for aid, data, n in attacker.get("forged", [])]
    applied: dict[tuple[int, bytes], list[int]] = {}
    for name, r in results.items():
        if name == "attacker":
            continue
        for aid, data, step in r.get("applied") or []:
            key = (int(aid), bytes.fromhex(data) if isinstance(data, str) else bytes(data))
            applied.setdefault(key, []).append(int(step))
    accepted = sum(any(s >= n for s in applied.get((aid, data), ())) for aid, data, n in forged)
    worst = 0.0
    for start, end in scenario.attacks.windows(scenario.duration_s):
        rows = (traj.t >= start - 1e-9) & (traj.t <= end + 1e-9)
        if rows.any():
            x1 = traj.x1[rows]
            worst = max(worst, float(np.max(x1.max(axis=1) - x1.min(axis=1))))
    return {
        "attack_frames_sent": len(forged),
        "attack_frames_accepted": int(accepted),
        "attack_frames_rejected": len(forged) - int(accepted),
        "attack_max_spread_m": worst,
    }


def fault_counters(
    scenario: Scenario, results: Mapping[str, Mapping[str, Any]]
) -> dict[str, Any]:
    """Injected faults and what the receivers made of them, over every node."""
    events = [e for r in results.values() for e in r.get("fault_events", [])]
    corrupted = {(e["id"], round(e["t"], 9)) for e in events if e["kind"] == "corrupted"}
    rejected = {(int(i), float(t)) for r in results.values() for i, t in r.get("crc_rejected", [])}
    detected = len(corrupted & rejected)
    status: dict[str, int] = {}
    for r in results.values():
        for name, count in r.get("e2e_status", {}).items():
            status[name] = status.get(name, 0) + int(count)
    desync = [int(d) * scenario.control_period_s
              for r in results.values() for d in r.get("desync_steps", [])]
    first_miss = [r["first_miss_t"] for r in results.values() if r.get("first_miss_t") is not None]
    out: dict[str, Any] = {
        "babble_events": sum(e["kind"] == "babble" for e in events),
        "bus_off_events": sum(e["kind"] == "bus_off" for e in events),
        "frames_bus_off": sum(int(r.get("frames_bus_off", 0)) for r in results.values()),
        "frames_dropped": sum(e["kind"] == "lost" for e in events),
        "frames_silenced": sum(e["kind"] == "silenced" for e in events),
        "frames_corrupted": len(corrupted),
        "corruptions_detected": detected,
        "corruptions_undetected": len(corrupted) - detected,
        "e2e_status": status,
        "safe_mode_steps": sum(int(r.get("safe_steps", 0)) for r in results.values()),
        "estimate_desync_s": {
            "count": len(desync),
            "mean": sum(desync) / len(desync) if desync else 0.0,
            "max": max(desync, default=0.0),
        },
    }
    silent = scenario.faults.silent
    if silent and first_miss:
        # Receivers notice a missing frame at the step's controller deadline, half a period in.
        start = min(s.start_s for s in silent)
        later = [t for t in first_miss if t >= start - 1e-12]
        if later:
            out["silence_detected_after_s"] = min(later) + 0.5 * scenario.control_period_s - start
    return out


def jitter_summary(sync_wall: Sequence[float], period: float) -> dict[str, float]:
    """Real-time pacing: SYNC period jitter |actual period - h| (p50, p99, max), seconds."""
    t = np.asarray(sync_wall, dtype=float)
    if t.size < 2:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    return spread(np.abs(np.diff(t) - period))
