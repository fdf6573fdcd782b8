"""Writing a run's output folder: summary.json, trajectory.csv and the plots.

Each file is written under a temporary name and renamed into place, so a
folder never holds a half-written file; files already there are replaced
only once their successors are complete.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from .metrics import consensus_metrics
from .reference import RunResult

__all__ = ["summarize", "write_json", "write_run_outputs"]


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(_clean(data), indent=2, sort_keys=False) + "\n", encoding="utf-8")
    tmp.replace(path)


def summarize(result: RunResult) -> dict[str, Any]:
    s = result.scenario
    traj = result.trajectory
    summary: dict[str, Any] = {
        "scenario": s.name,
        "mode": result.mode,
        "duration_s": s.n_steps * s.control_period_s,
        "control_period_s": s.control_period_s,
        "followers": s.n_followers,
        "quantizer": s.quantizer_kind,
        "quantizer_bits": s.make_quantizer().bits,
        "state_coding": s.state_coding,
        "zoom": {
            "enabled": s.zoom_enabled,
            "k0": s.k0,
            "psi": s.psi if s.zoom_enabled else None,
            "pi": s.pi if s.zoom_enabled else None,
            "final_k": float(traj.k[-1]),
            "final_beta": int(traj.beta[-1]),
            "zoom_in_events": int((traj.phase == 1).sum()),
            "zoom_out_events": int((traj.phase == -1).sum()),
        },
    }
    summary.update(
        consensus_metrics(
            traj.t, traj.m1, traj.m2, tolerance=s.settling_tolerance, u=traj.u, qu=traj.qu
        )
    )
    summary.update(result.counters)
    return summary


def write_run_outputs(
    result: RunResult, out_dir: Path, extra: dict[str, Any] | None = None, plots: bool = True
) -> dict[str, Any]:
    """Write summary.json, trajectory.csv and the plots; returns the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(result)
    if extra:
        summary.update(extra)
    tmp_csv = out_dir / "trajectory.csv.tmp"
    result.trajectory.write_csv(tmp_csv)
    tmp_csv.replace(out_dir / "trajectory.csv")
    if plots:
        from .plots import plot_trajectory  # matplotlib only when plotting

        plot_trajectory(result.trajectory, out_dir, title=f"({result.scenario.name})")
    write_json(out_dir / "summary.json", summary)
    return summary
