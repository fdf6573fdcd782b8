"""Replay a captured traffic log: read it, decode it through the DBC, measure it.

* :func:`replay` feeds every frame of a log (read by :func:`read_log`, see
  :mod:`canconsensus.studies.logs` for the readers and their damage policy) to a
  :class:`~canconsensus.network.traffic.TrafficMeter` (the measure the live logger
  node uses), so a run's log replays to the live run's figures; it writes
  ``summary.json`` and plots on request.
* :func:`play` (:mod:`canconsensus.studies.play`) puts the frames back on a
  python-can bus with their original relative timing (like can-utils ``canplayer``)
  and reports the timing error.

The readers and :func:`play` are importable from here too.

Speed
-----
A candump ``.log`` is parsed by a fast path (:mod:`canconsensus.studies.logs.candump`:
``str.split`` and ``bytes.fromhex``) for the usual line shape ``(ts) chan III#HEX [R|T]``;
every other line (extended, remote, FD, error frames, anything odd) goes to
python-can's ``CanutilsLogReader``, which stays the reader of record, so both
give identical messages (tested). The measure runs through the same
:class:`TrafficMeter` as the live logger, whose fast path for standard
data frames (:meth:`TrafficMeter.add_standard`: memoised table-driven wire
lengths, no decoding of STATE/CMD frames whose length already proves them
known) the tests hold equal to its generic path. On a 1,000,000-frame candump log this
decodes and measures about 2.3 to 2.8 times faster (CPU time) than
``cantools decode``.
"""

from __future__ import annotations

import logging
import math
import time
import tomllib
from pathlib import Path
from typing import Any

import cantools
import numpy as np
from cantools.database.can import Database

from canconsensus.errors import CanConsensusError, DbcError, LogFormatError, ScenarioError
from canconsensus.files import write_json
from canconsensus.network.codec import FrameCodec
from canconsensus.network.dbc import build_database, check_database, load_database
from canconsensus.network.traffic import PEAK_WINDOW_S, TrafficMeter
from canconsensus.plugins.mcap_log import read_attachments
from canconsensus.scenario.model import Scenario, load_scenario
from canconsensus.studies.logs import LOG_SUFFIXES, Damage, LogStream, read_log
from canconsensus.studies.logs.candump import candump_records
from canconsensus.studies.logs.stream import exc_line
from canconsensus.studies.play import play

LOG = logging.getLogger(__name__)

__all__ = [
    "LOG_SUFFIXES",
    "Damage",
    "LogStream",
    "play",
    "plot_replay",
    "read_log",
    "replay",
]

SCENARIO_ATTACHMENT = "scenario.toml"
DBC_ATTACHMENT = "network.dbc"


def _scenario_for(
    path: Path, attachments: dict[str, bytes], scenario: Scenario | str | Path | None
) -> tuple[Scenario, str]:
    raw = attachments.get(SCENARIO_ATTACHMENT)
    if raw is not None:
        where = f"{path}:{SCENARIO_ATTACHMENT}"
        try:
            data = tomllib.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ScenarioError(f"{where}: not valid TOML: {exc}") from None
        if scenario is not None:
            LOG.info("%s: using the scenario attached to the log, not %s", path, scenario)
        return Scenario.from_dict(data, where), where
    if isinstance(scenario, Scenario):
        return scenario, scenario.name
    spec = scenario if scenario is not None else "paper"
    return load_scenario(spec), str(spec)


def _database_for(
    path: Path, attachments: dict[str, bytes], dbc: str | Path | None, scenario: Scenario
) -> tuple[Any, str]:
    if dbc is not None:
        return load_database(dbc, scenario), str(dbc)
    raw = attachments.get(DBC_ATTACHMENT)
    if raw is not None:
        where = f"{path}:{DBC_ATTACHMENT}"
        try:
            db = cantools.database.load_string(
                raw.decode("utf-8", errors="replace"), database_format="dbc", strict=True
            )
        except Exception as exc:  # cantools raises many types on a malformed DBC
            raise DbcError(f"{where}: not a valid DBC: {exc_line(exc)}") from None
        if not isinstance(db, Database):
            raise DbcError(f"{where}: not a CAN database")
        check_database(db, scenario, where)
        return db, where
    return build_database(scenario), f"built from scenario {scenario.name!r}"


#: The peak load bins frames in 0.1 s windows from the first timestamp on; refuse spans
#: whose window array would not fit in memory (a stray absolute timestamp, say).
MAX_WINDOWS = 10**7


def _check_time_span(path: Path, meter: TrafficMeter) -> float:
    """The log's span from its first frame to its latest, seconds; one line if unusable."""
    times = np.asarray(meter._times, dtype=float)
    bad = np.flatnonzero(~np.isfinite(times))
    if bad.size:
        raise LogFormatError(
            f"{path}: frame {int(bad[0]) + 1} has timestamp {float(times[bad[0]])} "
            f"({bad.size} frame(s) without a finite time); the figures need real times"
        )
    first = meter._first_ts if meter._first_ts is not None else 0.0
    span = float(np.max(times) - first) if times.size else 0.0
    if not math.isfinite(span) or span / PEAK_WINDOW_S > MAX_WINDOWS:
        raise LogFormatError(
            f"{path}: timestamps run from {first:.6f} s to {float(np.max(times)):.6f} s; "
            f"a span of more than {MAX_WINDOWS * PEAK_WINDOW_S:.0f} s cannot be binned "
            "(a stray timestamp?)"
        )
    return span


def replay(
    path: str | Path,
    *,
    dbc: str | Path | None = None,
    scenario: Scenario | str | Path | None = None,
    out_dir: str | Path | None = None,
    plots: bool = True,
) -> dict[str, Any]:
    """Decode and measure a traffic log; the :meth:`TrafficMeter.summary` figures and more.

    The scenario comes from the log's ``scenario.toml`` attachment (MCAP),
    else ``scenario`` (a Scenario, a built-in name or a TOML path; default
    ``paper``). The DBC comes from ``dbc`` (validated against the scenario),
    else the log's ``network.dbc`` attachment, else the scenario's own.
    Frames the DBC does not know are counted in ``unknown_frames``. A damaged
    log gives the figures of the frames before the damage and a ``damage``
    entry; a log without a single frame raises :class:`LogFormatError`.

    With ``out_dir``, writes ``summary.json`` and (``plots=True``) the PNGs.
    """
    p = Path(path)
    stream = read_log(p)  # checks suffix and existence first
    attachments: dict[str, bytes] = {}
    if stream.format == "mcap":
        try:
            attachments = read_attachments(p)
        except Exception as exc:  # best effort on a damaged file
            LOG.warning("%s: attachments unreadable: %s", p, exc_line(exc))
    sc, scenario_source = _scenario_for(p, attachments, scenario)
    db, dbc_source = _database_for(p, attachments, dbc, sc)
    meter = TrafficMeter(sc, FrameCodec(db, sc))
    add_message = meter.add
    started = time.perf_counter()
    if stream.format == "log":
        add_standard = meter.add_standard
        for record in candump_records(p, stream):
            if isinstance(record, tuple):
                add_standard(record[0], record[1], record[2], record[3])
            else:
                add_message(record)
    else:
        for msg in stream:
            add_message(msg)
    meter.flush()
    elapsed = time.perf_counter() - started
    damage = stream.damage
    if meter.frames == 0:
        note = f": {damage.note()}" if damage is not None else ""
        raise LogFormatError(f"{p}: no CAN frames could be read{note}")
    span = _check_time_span(p, meter)
    summary: dict[str, Any] = {
        "mode": "replay",
        "source": str(p),
        "format": stream.format,
        "scenario": sc.name,
        "scenario_source": scenario_source,
        "dbc_source": dbc_source,
        "damaged": damage is not None,
        "damage": damage.as_dict() if damage is not None else None,
        "damage_note": damage.note() if damage is not None else None,
    }
    summary.update(meter.summary())
    # A log is written in order of reception; frames stamped earlier than the frame before
    # them on their channel (a log spliced or sorted by hand) make the windows and the step
    # filing unreliable: say how many.
    summary["timestamps_backwards"] = meter.timestamps_backwards
    summary["log_span_s"] = span  # from the first frame, as --play times it
    summary["elapsed_s"] = elapsed
    summary["frames_per_second_decoded"] = meter.frames / elapsed if elapsed > 0 else None
    if out_dir is not None:
        out = Path(out_dir)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CanConsensusError(f"{out}: cannot create output folder: {exc}") from None
        if plots:
            summary["plots"] = [str(x) for x in plot_replay(meter, out)]
        write_json(out / "summary.json", summary)
    return summary


def plot_replay(meter: TrafficMeter, out_dir: Path, window_s: float = PEAK_WINDOW_S) -> list[Path]:
    """bits_per_second.png, bus_load.png, position_errors.png and speeds.png of a replay."""
    # matplotlib only when plotting; canconsensus.report.plots selects the Agg backend.
    from canconsensus.report import plots

    plt = plots.plt
    plot_bus_traffic = plots.plot_bus_traffic

    paths = list(plot_bus_traffic(window_s, meter.windowed(window_s),
                                  meter.scenario.bitrate, out_dir))
    t, x1, x2 = meter.sensor_arrays()
    if not len(t):
        return paths
    followers = range(1, x1.shape[1])
    for name, values, ylabel, title in (
        ("position_errors.png", x1 - x1[:, :1], "x1_i - x1_0 (m)",
         "Measured position errors against the leader"),
        ("speeds.png", x2, "x2 (m/s)", "Measured speeds of the hanging points"),
    ):
        fig, ax = plt.subplots(figsize=(6, 3.2))
        if name == "speeds.png":
            ax.plot(t, values[:, 0], "k--", lw=1, label="leader")
        for i in followers:
            ax.plot(t, values[:, i], lw=1, label=f"follower {i}")
        ax.set(xlabel="t (s)", ylabel=ylabel, title=f"{title} (replay)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        paths.append(plots.save_figure(fig, out_dir / name))
    return paths
