"""A run's PNGs drawn off the critical path: in worker processes that import matplotlib
while the run goes on, and share the figures between them once it is done.

matplotlib's import (about 0.6 s) and the Agg rendering of eight figures (about 1.5 s)
used to follow the co-simulation in the ``canconsensus run`` process. The pool starts
its workers (spawned, so that no thread or open bus of the run is copied into them) when
the run starts; each imports matplotlib on another core while the co-simulation uses
this one, and after the run each draws its share of the figures. The files are those of
:func:`canconsensus.report.plots.plot_trajectory` and ``plot_bus_traffic``, byte for
byte: the same functions draw them.

There is one worker per CPU, at a lower priority than the run (they import in what the
run and its log writer leave, and draw on every core once the run is done). On a machine
with one CPU there is no other core to draw on: the pool then draws in this process,
after the run, as before.
"""

from __future__ import annotations

import atexit
import logging
import multiprocessing
import os
import signal
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from types import TracebackType

from canconsensus.consensus.trajectory import Trajectory
from canconsensus.report.figure_files import TRAJECTORY_FIGURE_FILES

__all__ = ["PlotPool"]

LOG = logging.getLogger(__name__)


def _available_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


#: How much lower than the run's the plot workers' priority is (nice).
PLOT_NICENESS = 10


def _warm_up() -> None:
    """Worker start: ignore Ctrl-C (the run's process handles it) and import matplotlib."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # A worker imports matplotlib while the run and its log writer hold the CPUs, so it
    # takes only what they leave (nice); after the run nothing else wants them.
    os.nice(PLOT_NICENESS)
    # The run's process waits for its workers to exit, and an interpreter that has
    # matplotlib and numpy loaded takes a few tenths of a second to tear them down. A
    # worker has nothing to flush by then (each figure is written and renamed by its job,
    # results go back as they are made), so it ends at the first exit handler instead.
    atexit.register(os._exit, 0)
    import canconsensus.report.plots  # noqa: F401  (the import is the point)


def _ready() -> int:
    return os.getpid()


def _trajectory_figures(
    traj: Trajectory, out_dir: Path, title: str, names: Sequence[str] | None = None
) -> list[Path]:
    """The trajectory figures ``names`` (all of :data:`~canconsensus.report.plots.
    TRAJECTORY_FIGURES` by default)."""
    from canconsensus.report.plots import plot_trajectory

    return plot_trajectory(traj, out_dir, title, only=names)


def _traffic_figures(
    window_s: float, bits_by_class: Mapping[str, Sequence[float]], bitrate: float,
    out_dir: Path,
) -> list[Path]:
    from canconsensus.report.plots import plot_bus_traffic

    return plot_bus_traffic(window_s, bits_by_class, bitrate, out_dir)


class PlotPool:
    """Draws a run's figures; :meth:`paths` waits for them, in the order they were asked.

    Use it as a context manager around the run: leaving it before :meth:`paths` (an
    error, Ctrl-C) cancels what was not drawn yet.
    """

    def __init__(self, workers: int = 2) -> None:
        # One worker per CPU, at a lower priority (PLOT_NICENESS): while the run goes on they
        # import matplotlib in what the run and its log writer leave of the CPUs, and after
        # it they draw on all of them. (At equal priority a second worker's start came out
        # of the log writer's core; one worker drew the eight figures on one core after the
        # run. Two at nice 10: about 3% off the whole command, in three interleaved runs on
        # each bus.) On one CPU there is no other core: the figures are drawn in this
        # process after the run.
        cpus = _available_cpus()
        self._workers = min(workers, cpus) if cpus > 1 else 0
        self._pool: ProcessPoolExecutor | None = None
        self._jobs: list[Future[list[Path]]] = []
        self._drawn: list[Path] = []
        if self._workers >= 1:
            self._pool = ProcessPoolExecutor(
                self._workers, mp_context=multiprocessing.get_context("spawn"),
                initializer=_warm_up,
            )
            for _ in range(self._workers):  # start them now: they import while the run goes
                self._pool.submit(_ready)

    def __enter__(self) -> PlotPool:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def trajectory(self, traj: Trajectory, out_dir: Path, title: str = "") -> None:
        """Draw the trajectory's figures (:data:`~canconsensus.report.plots.TRAJECTORY_FIGURES`)."""
        if self._pool is None:
            self._drawn += _trajectory_figures(traj, out_dir, title)
            return
        # One job per figure: a worker that is done takes the next, so the two end
        # together (in shares of three, the worker that drew the traffic figures first
        # drew three more after them, while the other waited).
        for name in TRAJECTORY_FIGURE_FILES:
            self._jobs.append(self._pool.submit(_trajectory_figures, traj, out_dir, title,
                                                (name,)))

    def bus_traffic(
        self, window_s: float, bits_by_class: Mapping[str, Sequence[float]], bitrate: float,
        out_dir: Path,
    ) -> None:
        """Draw the bits per second and bus load figures."""
        bits = {name: list(values) for name, values in bits_by_class.items()}
        if self._pool is None:
            self._drawn += _traffic_figures(window_s, bits, bitrate, out_dir)
            return
        self._jobs.append(self._pool.submit(_traffic_figures, window_s, bits, bitrate, out_dir))

    def paths(self) -> list[Path]:
        """Every figure asked for, once drawn (a worker's error is raised here)."""
        for job in self._jobs:
            self._drawn += job.result()
        self._jobs = []
        return list(self._drawn)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
