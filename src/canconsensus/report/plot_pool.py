"""A run's PNGs drawn off the critical path: in worker processes that import matplotlib
while the run goes on, and share the figures between them once it is done.

matplotlib's import (about 0.6 s) and the Agg rendering of eight figures (about 1.5 s)
used to follow the co-simulation in the ``canconsensus run`` process. The pool starts
its workers (spawned, so that no thread or open bus of the run is copied into them) when
the run starts; each imports matplotlib on another core while the co-simulation uses
this one, and after the run each draws its share of the figures. The files are those of
:func:`canconsensus.report.plots.plot_trajectory` and ``plot_bus_traffic``, byte for
byte: the same functions draw them.

On Linux one worker imports matplotlib, at a lower priority than the run (in what the run
and its log writer leave of the CPUs); once the run is done it forks a child per further
CPU, which has matplotlib loaded already, and they draw their shares of the figures side
by side. (A second worker importing matplotlib beside the first, as elsewhere, cost the
run's co-simulation about 0.4 s of a 3 s share of the two CPUs: the paper on the timed bus,
two interleaved runs each.) Where there is no fork, there is one worker per CPU, each
importing matplotlib. On a machine with one CPU there is no other core to draw on: the
pool then draws in this process, after the run.
"""

from __future__ import annotations

import atexit
import logging
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, NamedTuple

from canconsensus.consensus.trajectory import Trajectory
from canconsensus.report.figure_files import (
    MEASURED_FIGURE_FILES,
    TRAFFIC_FIGURE_FILES,
    TRAJECTORY_FIGURE_FILES,
)

if TYPE_CHECKING:  # matplotlib: only in the processes that draw
    from canconsensus.report.plots import Sheet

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
    traj: Trajectory, out_dir: Path, title: str, names: Sequence[str] | None = None,
    *, sheet: Sheet | None = None,
) -> list[Path]:
    """The trajectory figures ``names`` (all of :data:`~canconsensus.report.plots.
    TRAJECTORY_FIGURES` by default)."""
    from canconsensus.report.plots import plot_trajectory

    return plot_trajectory(traj, out_dir, title, only=names, sheet=sheet)


def _traffic_figures(
    window_s: float, bits_by_class: Mapping[str, Sequence[float]], bitrate: float,
    out_dir: Path, bits_by_bus: Mapping[str, Sequence[float]] | None = None,
    *, sheet: Sheet | None = None,
) -> list[Path]:
    from canconsensus.report.plots import plot_bus_traffic

    return plot_bus_traffic(window_s, bits_by_class, bitrate, out_dir, bits_by_bus,
                            sheet=sheet)


def _measured_figures(
    t: Any, x1: Any, x2: Any, out_dir: Path, names: Sequence[str] | None = None,
    *, sheet: Sheet | None = None,
) -> list[Path]:
    """A replay's measured-trajectory figures ``names`` (all of :data:`~canconsensus.
    report.figure_files.MEASURED_FIGURE_FILES` by default)."""
    from canconsensus.report.plots import plot_measured

    return plot_measured(t, x1, x2, out_dir, only=names, sheet=sheet)


class FigureTask(NamedTuple):
    """One job for a drawing process: ``draw(*args, sheet=...)`` (a module-level
    function, so that the task pickles), which draws ``figures`` figures on the
    process's :class:`~canconsensus.report.plots.Sheet` (or on one of its own)."""

    draw: Callable[..., list[Path]]
    args: tuple[Any, ...]
    figures: int = 1


def _draw(task: FigureTask, sheet: Sheet | None = None) -> list[Path]:
    return task.draw(*task.args, sheet=sheet)


def _draw_share(tasks: Sequence[FigureTask], share: Sequence[int]) -> list[list[Path]]:
    """Draw the tasks of ``share`` on one sheet: each task's paths."""
    from canconsensus.report.plots import Sheet

    with Sheet() as sheet:
        return [_draw(tasks[i], sheet) for i in share]


def _shares(tasks: Sequence[FigureTask], parts: int) -> list[list[int]]:
    """The tasks' indices in ``parts`` shares of about as many figures each (the tasks
    with the most figures first, each to the share with the fewest so far)."""
    shares: list[list[int]] = [[] for _ in range(parts)]
    weights = [0] * parts
    for i in sorted(range(len(tasks)), key=lambda i: -tasks[i].figures):
        lightest = weights.index(min(weights))
        shares[lightest].append(i)
        weights[lightest] += tasks[i].figures
    return shares


def _draw_forked(tasks: Sequence[FigureTask], parts: int) -> list[Path]:
    """Draw ``tasks`` in this worker and ``parts - 1`` children forked from it (which
    inherit its matplotlib); every figure's paths, in the tasks' order.

    Written by hand because a pool's workers each start by importing what they need,
    and the point here is that one import serves every process that draws. The worker
    has no threads (a process pool's worker runs its jobs in its main thread), so a fork
    of it is safe; a child draws its share, writes its paths (or its error) to a pipe and
    ends at once, without running any exit handler.
    """
    shares = _shares(tasks, parts)
    children: list[tuple[int, int]] = []  # (pid, read end of its pipe)
    for share in shares[1:]:
        if not share:
            continue
        read_end, write_end = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child
            os.close(read_end)
            status = 0
            try:
                lines = [f"{i}\t{path}" for i, paths in zip(share, _draw_share(tasks, share),
                                                              strict=True)
                         for path in paths]
            except BaseException as exc:  # reported to the worker, which raises it
                lines, status = [f"error\t{type(exc).__name__}: {exc}"], 1
            with os.fdopen(write_end, "w", encoding="utf-8") as out:
                out.write("\n".join(lines))
            os._exit(status)
        os.close(write_end)
        children.append((pid, read_end))
    drawn: dict[int, list[Path]] = {i: [] for i in range(len(tasks))}
    errors: list[str] = []
    try:
        drawn.update(zip(shares[0], _draw_share(tasks, shares[0]), strict=True))
    finally:
        for pid, read_end in children:
            with os.fdopen(read_end, encoding="utf-8") as answer:
                text = answer.read()
            _, status = os.waitpid(pid, 0)
            for line in filter(None, text.split("\n")):
                key, _, value = line.partition("\t")
                if key == "error":
                    errors.append(value)
                else:
                    drawn[int(key)].append(Path(value))
            if status and not errors:
                errors.append(f"a plot process ended with status {status}")
    if errors:
        raise RuntimeError(f"drawing the plots failed: {errors[0]}")
    return [path for i in range(len(tasks)) for path in drawn[i]]


class PlotPool:
    """Draws a run's figures; :meth:`paths` waits for them, in the order they were asked.

    Use it as a context manager around the run: leaving it before :meth:`paths` (an
    error, Ctrl-C) cancels what was not drawn yet.
    """

    def __init__(self, workers: int = 2) -> None:
        # ``workers`` processes draw (at most one per CPU), at a lower priority
        # (PLOT_NICENESS): while the run goes on the pool's worker imports matplotlib in
        # what the run and its log writer leave of the CPUs, and after it they draw on all
        # of them. (At equal priority a worker's start came out of the log writer's core.)
        # On Linux the pool has one worker, which forks the others when there is work (see
        # the module's docstring); elsewhere one worker per drawing process. On one CPU
        # there is no other core: the figures are drawn in this process after the run.
        cpus = _available_cpus()
        self._workers = min(workers, cpus) if cpus > 1 else 0
        self._fork = self._workers > 1 and sys.platform == "linux"
        self._pool: ProcessPoolExecutor | None = None
        self._jobs: list[Future[list[Path]]] = []
        self._pending: list[FigureTask] = []  # fork: asked for, sent with the trajectory
        self._drawn: list[Path] = []
        if self._workers >= 1:
            processes = 1 if self._fork else self._workers
            self._pool = ProcessPoolExecutor(
                processes, mp_context=multiprocessing.get_context("spawn"),
                initializer=_warm_up,
            )
            # A worker must ignore Ctrl-C from its first instruction: the run's process
            # handles it, and a spawned interpreter that gets it while it still imports (before
            # _warm_up) prints a traceback of its own. It inherits an ignored SIGINT (and
            # Python keeps it); only the main thread may set it.
            main = threading.current_thread() is threading.main_thread()
            previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
            try:
                for _ in range(processes):  # start them now: they import while the run goes
                    self._pool.submit(_ready)
            finally:
                if previous is not None:
                    signal.signal(signal.SIGINT, previous)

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
        self._submit_each([FigureTask(_trajectory_figures, (traj, out_dir, title, (name,)))
                           for name in TRAJECTORY_FIGURE_FILES])

    def measured(self, t: Any, x1: Any, x2: Any, out_dir: Path) -> None:
        """Draw a replay's measured-trajectory figures (:func:`~canconsensus.report.plots.
        plot_measured`: ``t``, and ``x1``, ``x2`` by agent)."""
        if self._pool is None:
            self._drawn += _measured_figures(t, x1, x2, out_dir)
            return
        self._submit_each([FigureTask(_measured_figures, (t, x1, x2, out_dir, (name,)))
                           for name in MEASURED_FIGURE_FILES])

    def _submit_each(self, tasks: Sequence[FigureTask]) -> None:
        """The last figures asked for, with those pending: the drawing starts."""
        assert self._pool is not None
        if self._fork:  # one job: the worker and its forks share every figure asked for
            self._submit_pending(tasks)
            return
        # One job per figure: a worker that is done takes the next, so the two end
        # together (in shares of three, the worker that drew the traffic figures first
        # drew three more after them, while the other waited).
        for task in tasks:
            self._jobs.append(self._pool.submit(_draw, task))

    def _submit_pending(self, tasks: Sequence[FigureTask] = ()) -> None:
        assert self._pool is not None
        pending, self._pending = [*self._pending, *tasks], []
        if pending:
            self._jobs.append(self._pool.submit(_draw_forked, pending, self._workers))

    def bus_traffic(
        self, window_s: float, bits_by_class: Mapping[str, Sequence[float]], bitrate: float,
        out_dir: Path, bits_by_bus: Mapping[str, Sequence[float]] | None = None,
    ) -> None:
        """Draw the bits per second and bus load figures (``bits_by_bus``: the load of each
        bus, where there are several)."""
        bits = {name: list(values) for name, values in bits_by_class.items()}
        buses = (None if bits_by_bus is None
                 else {name: list(values) for name, values in bits_by_bus.items()})
        if self._pool is None:
            self._drawn += _traffic_figures(window_s, bits, bitrate, out_dir, buses)
            return
        task = FigureTask(_traffic_figures, (window_s, bits, bitrate, out_dir, buses),
                          len(TRAFFIC_FIGURE_FILES))
        if self._fork:  # drawn with the trajectory's figures, or by paths()
            self._pending.append(task)
            return
        self._jobs.append(self._pool.submit(_draw, task))

    def paths(self) -> list[Path]:
        """Every figure asked for, once drawn (a worker's error is raised here)."""
        if self._pending:
            self._submit_pending()
        for job in self._jobs:
            self._drawn += job.result()
        self._jobs = []
        return list(self._drawn)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
