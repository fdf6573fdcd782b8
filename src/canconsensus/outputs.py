"""Writing a run's output folder: summary.json, trajectory.csv and the plots.

Each file is written under a temporary name and renamed into place, so a
folder never holds a half-written file; files already there are replaced
only once their successors are complete.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .metrics import consensus_metrics
from .reference import RunResult

__all__ = [
    "previous_run_files", "remove_stale_outputs", "replace_text", "summarize", "write_json",
    "write_run_outputs",
]


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def replace_text(path: Path, text: str) -> None:
    """Write a whole text file so that no reader ever sees half of it.

    A regular file (or a new one) is written under a temporary name beside it and
    renamed into place. A symbolic link is followed: its target is replaced, the link
    stays. A FIFO, a device (``/dev/stdout``) or a socket is written into directly, as
    a shell redirection would: renaming over it would put a regular file in its place.
    """
    if _is_open_descriptor(path):
        # /dev/stdout, /dev/fd/3: a file the shell opened for us, with the mode it chose
        # (``>>`` appends). Reopened for appending, writes land where the shell's would.
        with path.open("a", encoding="utf-8") as fh:
            fh.write(text)
        return
    if path.exists() and not path.is_file() and not path.is_dir():  # stat follows links
        with path.open("w", encoding="utf-8") as fh:
            fh.write(text)
        return
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise


def _is_open_descriptor(path: Path) -> bool:
    """Whether ``path`` names a descriptor of this process (Linux: /dev/fd -> /proc/self/fd)."""
    text = str(path)
    if text in ("/dev/stdout", "/dev/stderr") or text.startswith(("/dev/fd/", "/proc/self/fd/")):
        return True
    return path.is_symlink() and os.path.realpath(path).startswith("/proc/")


def write_json(path: Path, data: Any) -> None:
    replace_text(path, json.dumps(_clean(data), indent=2, sort_keys=False) + "\n")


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
    result: RunResult,
    out_dir: Path,
    extra: dict[str, Any] | None = None,
    plots: bool = True,
    written: list[Path] | None = None,
    also: Sequence[str] = (),
) -> dict[str, Any]:
    """Write summary.json, trajectory.csv and the plots; returns the summary.

    summary.json lists under ``files`` every file of the run: these, and ``also`` (the
    run's logs and traffic plots, written by others). ``written``, if given, gets the
    path of every file written here.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(result)
    if extra:
        summary.update(extra)
    paths = []
    tmp_csv = out_dir / "trajectory.csv.tmp"
    result.trajectory.write_csv(tmp_csv)
    paths.append(tmp_csv.replace(out_dir / "trajectory.csv"))
    if plots:
        from .plots import plot_trajectory  # matplotlib only when plotting

        paths += plot_trajectory(result.trajectory, out_dir, title=f"({result.scenario.name})")
    summary["files"] = sorted({p.name for p in paths} | set(also) | {"summary.json"})
    write_json(out_dir / "summary.json", summary)
    paths.append(out_dir / "summary.json")
    if written is not None:
        written.extend(paths)
    return summary


def previous_run_files(out_dir: Path) -> list[str]:
    """The files an earlier run listed in its summary.json (none if it listed none)."""
    try:
        files = json.loads((out_dir / "summary.json").read_text("utf-8")).get("files", [])
    except (OSError, ValueError, AttributeError):
        return []
    if not isinstance(files, list):
        return []
    # plain names only: a summary.json edited by hand cannot reach outside the folder
    return [f for f in files if isinstance(f, str) and f and "/" not in f and "\\" not in f
            and f not in (".", "..")]


def remove_stale_outputs(
    out_dir: Path, previous: Sequence[str], written: Sequence[Path]
) -> list[Path]:
    """After a run succeeded: take away the files that the earlier run in this folder wrote
    (as its summary.json lists them) and this one did not write again (its plots after
    ``--no-plots``, its run.mcap after ``--log-format csv``), so the folder describes one
    run. Files no run of ours listed (a user's own) stay."""
    keep = {p.name for p in written}
    removed = []
    for name in previous:
        path = out_dir / name
        if name not in keep and path.is_file():
            path.unlink()
            removed.append(path)
    return removed
