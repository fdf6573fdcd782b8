"""A run's output folder: summary.json, trajectory.csv and the plots.

Files are written atomically (:mod:`canconsensus.files`); a rerun into the same folder
takes away the earlier run's files that it does not write again, and nothing else.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from canconsensus.errors import CanConsensusError
from canconsensus.files import write_json
from canconsensus.report.plot_pool import PlotPool
from canconsensus.report.summary import RunResult
from canconsensus.sim.processes import NODES_FOLDER

__all__ = ["RUN_FOLDERS", "previous_run_files", "remove_stale_outputs", "write_run_outputs"]

#: The folders a run writes (listed under ``files`` with its files), taken away whole by a
#: later run that does not write them again; no other folder is ever removed.
RUN_FOLDERS = frozenset({NODES_FOLDER})


def write_run_outputs(
    result: RunResult,
    out_dir: Path,
    plots: bool | PlotPool = True,
    written: list[Path] | None = None,
    also: Sequence[str] = (),
) -> dict[str, Any]:
    """Write summary.json, trajectory.csv and the plots of a run; returns the summary.

    summary.json lists under ``files`` every file of the run: these, and ``also`` (the
    run's logs, written by others). ``written``, if given, gets the path of every file
    written here. ``plots`` may be a :class:`PlotPool` that draws them, and the figures
    asked of it before (the bus traffic), while this writes trajectory.csv.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = result._summary
    paths = []
    title = f"({result.scenario.name})"
    pool = plots if isinstance(plots, PlotPool) else None
    if pool is not None:
        pool.trajectory(result.trajectory, out_dir, title)
    tmp_csv = out_dir / "trajectory.csv.tmp"
    try:
        result.trajectory.write_csv(tmp_csv)
    except OSError as exc:  # a full disk: the earlier run's trajectory.csv stays
        tmp_csv.unlink(missing_ok=True)
        raise CanConsensusError(
            f"{out_dir / 'trajectory.csv'}: cannot write: {exc.strerror or exc}") from None
    paths.append(tmp_csv.replace(out_dir / "trajectory.csv"))
    if pool is not None:
        paths += pool.paths()
    elif plots:
        from canconsensus.report.plots import plot_trajectory  # matplotlib only when plotting

        paths += plot_trajectory(result.trajectory, out_dir, title=title)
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
        if name in keep:
            continue
        if path.is_file():
            path.unlink()
            removed.append(path)
        elif name in RUN_FOLDERS and path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
            removed.append(path)
    return removed
