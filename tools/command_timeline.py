#!/usr/bin/env python3
"""Where the wall time of one ``canconsensus run`` goes: its phases, in this process.

    python tools/command_timeline.py paper                        # the README's command
    python tools/command_timeline.py paper --bus timed --bitrate 500000
    python tools/command_timeline.py --json paper --no-plots

runs ``canconsensus run ARGS`` (``--out`` defaults to a temporary folder) in this
process, marking when each phase ends, and prints one line per phase (seconds from this
tool's start: the interpreter's own start-up, some 20 ms, is before it), then the CPU
seconds of this process and of its helpers (the log writer, the plot workers and their
forks), and the least wall time those CPU seconds allow on this machine's CPUs. A
measurement, not a test: the figures are this machine's at this moment.

The phases are found by wrapping the functions that begin and end them; each phase ends
when the next begins, so the lines add up to the whole.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import resource
import sys
import tempfile
import time
from collections.abc import Iterator
from typing import Any

T0 = time.perf_counter()


class Timeline:
    """Phase names in the order their ends were marked, with the time of each end."""

    def __init__(self) -> None:
        self.ends: list[tuple[str, float]] = []
        self._wrapped: list[tuple[Any, str, Any]] = []  # (owner, name, the original)

    def mark(self, phase: str) -> None:
        self.ends.append((phase, time.perf_counter() - T0))

    def wrap(self, owner: Any, name: str, before: str, after: str | None = None) -> None:
        """Mark ``before`` ended when ``owner.name`` is called, ``after`` when it returns."""
        fn = getattr(owner, name)

        @functools.wraps(fn)
        def wrapped(*args: Any, **kwargs: Any) -> Any:
            self.mark(before)
            result = fn(*args, **kwargs)
            if after is not None:  # a phase that raised did not end: the command failed
                self.mark(after)
            return result

        self._wrapped.append((owner, name, fn))
        setattr(owner, name, wrapped)

    def unwrap(self) -> None:
        """Put back every function :meth:`wrap` replaced."""
        while self._wrapped:
            owner, name, fn = self._wrapped.pop()
            setattr(owner, name, fn)

    def phases(self) -> list[tuple[str, float, float]]:
        """(phase, its end, its length), each phase running from the end before it."""
        out, last = [], 0.0
        for phase, end in self.ends:
            out.append((phase, end, end - last))
            last = end
        return out


@contextlib.contextmanager
def instrumented(timeline: Timeline) -> Iterator[None]:
    import canconsensus.api
    import canconsensus.cli.run_cmd
    import canconsensus.sim.lockstep
    from canconsensus.report.plot_pool import PlotPool
    from canconsensus.sim.nodes.logger import LoggerNode

    timeline.mark("start-up: the interpreter and canconsensus.cli imported")
    timeline.wrap(canconsensus.cli.run_cmd, "scenario_from_args", "command line parsed",
                  "scenario loaded and the zoom designed")
    for name in ("drive_timed", "drive_wall", "_drive"):
        timeline.wrap(canconsensus.sim.lockstep, name,
                      "set-up: DBC, codec, nodes, log writer and plot worker started",
                      "the co-simulation (its drive loop)")
    timeline.wrap(LoggerNode, "shutdown", "node results", "logs: the writer's tail, closed")
    timeline.wrap(canconsensus.api, "write_run_outputs", "summary assembled")
    timeline.wrap(PlotPool, "paths", "trajectory.csv", "figures: drawn after the run")
    timeline.wrap(PlotPool, "close", "summary.json", "plot workers ended")
    try:
        yield
    finally:
        timeline.unwrap()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("args", nargs=argparse.REMAINDER,
                        help="what follows `canconsensus run` (a scenario and its flags)")
    ns = parser.parse_args()
    timeline = Timeline()
    with tempfile.TemporaryDirectory() as tmp, instrumented(timeline):
        from canconsensus.cli.main import main as canconsensus_main

        args = list(ns.args)
        if "--out" not in args:
            args += ["--out", os.path.join(tmp, "run")]
        with contextlib.redirect_stdout(sys.stderr):  # the headline
            status = canconsensus_main(["run", *args])
        if status != 0:  # the command said what went wrong: no timeline of a failed run
            return status
        timeline.mark("the rest: run folder tidied, the command returned")
    own = resource.getrusage(resource.RUSAGE_SELF)
    helpers = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_self, cpu_helpers = own.ru_utime + own.ru_stime, helpers.ru_utime + helpers.ru_stime
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)
    wall = time.perf_counter() - T0
    report: dict[str, Any] = {
        "phases": [{"phase": p, "end_s": end, "seconds": length}
                   for p, end, length in timeline.phases()],
        "wall_s": wall, "cpu_s": {"this_process": cpu_self, "helpers": cpu_helpers},
        "cpus": cpus, "least_wall_s": max(cpu_self, (cpu_self + cpu_helpers) / cpus),
    }
    if ns.json:
        print(json.dumps(report, indent=2))
        return status
    for item in report["phases"]:
        print(f"{item['end_s']:7.3f} s  {item['seconds']:6.3f} s  {item['phase']}")
    print(f"wall {wall:.3f} s; CPU {cpu_self:.3f} s here + {cpu_helpers:.3f} s in helpers, "
          f"on {cpus} CPUs at least {report['least_wall_s']:.3f} s of wall time")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
