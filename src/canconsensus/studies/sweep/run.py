"""Running a sweep: resolve the grid, resume what is saved, run the rest, write the results."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, TextIO

from canconsensus.errors import ParameterError
from canconsensus.scenario.model import Scenario
from canconsensus.studies.sweep.executors import (
    Job,
    dask_client,
    default_jobs,
    run_dask,
    run_pool,
    run_serial,
)
from canconsensus.studies.sweep.front import x_costs
from canconsensus.studies.sweep.grid import SweepGrid, point_scenario
from canconsensus.studies.sweep.headline import DEFAULT_TARGET_ERROR, headline
from canconsensus.studies.sweep.point import DEFAULT_BUS, DEFAULT_X, SWEEP_BUSES, point_id
from canconsensus.studies.sweep.progress import Progress
from canconsensus.studies.sweep.results import SweepOutcome, write_results
from canconsensus.studies.sweep.secoc_cost import secoc_cost
from canconsensus.studies.sweep.storage import load_point, point_path, save_point


def _expected_cost(scenario: Scenario) -> tuple[int, bool]:
    """How long a point will take, for ordering: the frames it sends at most (every
    step: SYNC, a SENSOR and a STATE per hanging point, a CMD per follower), and
    periodic before event-triggered, which sends no more and usually fewer."""
    n_agents = scenario.graph.n_agents
    return (scenario.n_steps * (1 + 2 * n_agents + scenario.n_followers),
            not scenario.event_triggered)


def run_sweep(
    base: Scenario,
    grid: SweepGrid,
    out_dir: Path,
    *,
    jobs: int | None = None,
    scheduler: str | None = None,
    target_error: float = DEFAULT_TARGET_ERROR,
    progress: TextIO | None = None,
    plots: bool = True,
    banner: str | None = None,
    bus: str = DEFAULT_BUS,
    x: str = DEFAULT_X,
) -> SweepOutcome:
    """Run every point of ``grid`` not yet in ``out_dir/points`` and write the results.

    Points run in a process pool of ``jobs`` workers (default
    :func:`default_jobs`; 1 runs them in this process), or on the Dask
    cluster at ``scheduler`` (``tcp://HOST:PORT``). Each finished point is
    saved at once as ``points/<id>.json``; a Ctrl-C stops the sweep, keeps
    every finished point and still writes the results of what is done
    (``outcome.interrupted``). ``banner`` goes to ``progress`` once the points
    are valid and the cluster is reached, so a failure before is its only line.
    Every point runs on ``bus`` (:data:`~canconsensus.studies.sweep.point.SWEEP_BUSES`).
    The front, the headline and the plot rank the points on ``x``
    (:data:`~canconsensus.studies.sweep.point.X_AXES`): ``bits`` (bits per second on the
    wire) or ``bus-load`` (the share of time on the wire).
    """
    if bus not in SWEEP_BUSES:
        raise ParameterError(f"bus {bus!r}: a sweep runs on {' or '.join(SWEEP_BUSES)}")
    cost, _ = x_costs(x)
    started = time.perf_counter()
    resolved: dict[str, Scenario] = {}
    for point in grid.points():  # validate every point before running any
        scenario = point_scenario(base, point)
        resolved.setdefault(point_id(scenario, bus), scenario)
    points_dir = out_dir / "points"
    rows: dict[str, dict[str, Any]] = {}
    pending: list[Job] = []
    for pid, scenario in resolved.items():
        row = load_point(point_path(points_dir, pid), pid)
        if row is not None:
            rows[pid] = row
        else:
            pending.append((pid, scenario.data, scenario.source, bus))
    # Longest first, so that the pool does not end on one long point while the other
    # workers idle (results keep the grid's order whatever order points run in).
    pending.sort(key=lambda job: _expected_cost(resolved[job[0]]), reverse=True)
    # Connect before any file is made: no Dask or no cluster is one line, no empty folder.
    dask = dask_client(scheduler) if scheduler and pending else None
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        points_dir.mkdir(exist_ok=True)
    except BaseException:
        if dask is not None:
            dask[0].close()
        raise
    if progress is not None and banner:
        print(banner, file=progress, flush=True)
    skipped = len(rows)
    failed: list[dict[str, Any]] = []
    failed_ids: set[str] = set()
    bar = Progress(progress, len(resolved), skipped)
    if progress is not None and skipped:
        bar.show()

    def on_result(pid: str, row: dict[str, Any] | None, exc: BaseException | None) -> None:
        # Called again for a point whose filing a Ctrl-C cut short: it must come out the
        # same. A row counts once its point file is written (results.json lists no row
        # that points/ has not kept).
        if pid in rows or pid in failed_ids:
            return
        if row is None:
            message = str(exc).splitlines()[0] if exc is not None and str(exc) else repr(exc)
            failed.append({"point_id": pid, "error": f"{type(exc).__name__}: {message}"})
            failed_ids.add(pid)
            bar.update(failed=True)
            return
        row["point_id"] = pid  # the id this machine gave it (a worker's may differ)
        save_point(points_dir, pid, row)
        rows[pid] = row
        bar.update()

    interrupted = False
    if pending:
        if dask is not None:
            interrupted = run_dask(pending, dask, on_result)
        else:
            n_workers = min(jobs or default_jobs(), len(pending))
            if n_workers <= 1:
                interrupted = run_serial(pending, on_result)
            else:
                interrupted = run_pool(pending, n_workers, on_result)
    bar.close()

    ordered = [rows[pid] for pid in resolved if pid in rows]
    outcome = SweepOutcome(
        rows=ordered, total=len(resolved), ran=len(rows) - skipped, skipped=skipped,
        failed=failed, interrupted=interrupted, out_dir=out_dir,
    )
    outcome.headline = headline(ordered, target_error, cost=cost)
    outcome.secoc_cost = secoc_cost(ordered, outcome.headline)
    outcome.wall_time_s = time.perf_counter() - started
    write_results(out_dir, outcome, base=base, grid=grid, plots=plots, x=x)
    return outcome
