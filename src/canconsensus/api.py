"""The public API: what a notebook or a script calls, and what the CLI is a thin layer over.

    import canconsensus
    result = canconsensus.run("paper", duration_s=5.0)
    result.accuracy.final_position_error, result.traffic.bits_per_second

Every function takes a scenario as a :class:`~canconsensus.scenario.model.Scenario`, a
built-in name (``paper``, ``single``) or a TOML path, and scenario overrides as keyword
arguments (those of :meth:`Scenario.with_overrides`: ``duration_s``, ``quantizer``,
``zoom``, ``state_coding``, ``event_triggered``, and ``extra``, a mapping of TOML
sections, e.g. ``extra={"faults": {"loss_state": 0.1}, "seed": 1}``).
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from canconsensus.consensus.design import ZoomDesign
from canconsensus.errors import CanConsensusError, ParameterError
from canconsensus.files import first_missing, remove_empty_tree
from canconsensus.report.plot_pool import PlotPool
from canconsensus.report.run_folder import (
    previous_run_files,
    remove_stale_outputs,
    write_run_outputs,
)
from canconsensus.report.summary import ReplayResult, RunResult, summarize
from canconsensus.scenario.model import Scenario
from canconsensus.scenario.model import load_scenario as _load
from canconsensus.sim.assemble import jitter_summary
from canconsensus.sim.buses import BusConfig
from canconsensus.sim.lockstep import run_cosim
from canconsensus.sim.nodes.base import bus_for_class
from canconsensus.sim.processes import NODES_FOLDER, run_processes
from canconsensus.sim.reference import run_reference

__all__ = ["DEFAULT_LOG_FORMATS", "design", "load_scenario", "reference", "replay", "run",
           "sweep"]

#: The logs a run writes unless told otherwise: run.log (candump) and run.mcap.
DEFAULT_LOG_FORMATS = ("log", "mcap")


def load_scenario(scenario: Scenario | str | Path, **overrides: Any) -> Scenario:
    """A scenario from a built-in name or a TOML path, with overrides applied."""
    sc = scenario if isinstance(scenario, Scenario) else _load(str(scenario))
    return sc.with_overrides(**overrides) if overrides else sc


def design(scenario: Scenario | str | Path = "paper", **overrides: Any) -> ZoomDesign:
    """The Lyapunov zoom design (eta, eigenvalues, psi, pi) of a scenario."""
    return load_scenario(scenario, **overrides).zoom_design


def reference(scenario: Scenario | str | Path = "paper", **overrides: Any) -> RunResult:
    """The bus-free reference loop: the trajectory any run over CAN must reproduce."""
    sim = run_reference(load_scenario(scenario, **overrides))
    return RunResult(sim.scenario, sim.mode, sim.trajectory, summarize(sim))


def run(
    scenario: Scenario | str | Path = "paper",
    *,
    bus: str = "virtual",
    bitrate: int | None = None,
    channel: str | None = None,
    plant_channel: str | None = None,
    bus_kwargs: Mapping[str, Any] | None = None,
    processes: bool = False,
    realtime: bool = False,
    step_timeout: float | None = None,
    out: str | Path | None = None,
    log_formats: Sequence[str] | None = None,
    plots: bool = True,
    keys: Keys = None,
    **overrides: Any,
) -> RunResult:
    """Co-simulate a scenario over CAN; with ``out``, also write its run folder.

    ``bus`` is a python-can interface (``virtual``, ``timed``, ``socketcan``, ...) with
    ``channel`` (and ``plant_channel`` for ``plant_io = "separate"``); ``bitrate`` is the
    one bitrate of the run: the bus runs at it and the wire figures are measured against
    it (default: the scenario's ``can.bitrate``). ``processes`` runs every node as its own
    OS process. ``out`` writes summary.json, trajectory.csv, the logs
    (``log_formats``, default log and mcap) and, with ``plots``, the PNGs, exactly as
    ``canconsensus run`` does; without ``out`` nothing is written. ``keys`` are the SecOC
    keys of a scenario with ``[protection] secoc``: a key file's path (``canconsensus
    keys``) or ``{node: 16-byte key}``.
    """
    sc = load_scenario(scenario, **overrides)
    config = BusConfig(bus, channel, plant_channel, bitrate, dict(bus_kwargs or {}))
    if out is None:
        return _simulate(sc, config, processes, realtime, step_timeout, None, (), None, keys)
    return write_run(sc, Path(out), config, processes=processes, realtime=realtime,
                     step_timeout=step_timeout, log_formats=log_formats, plots=plots,
                     keys=keys)


#: SecOC keys as the API takes them: a key file's path, or node name -> AES-128 key.
Keys = str | Path | Mapping[str, bytes] | None


def _key_material(keys: Keys, scenario: Scenario) -> tuple[Mapping[str, bytes] | None,
                                                              Path | None]:
    """(the keys, the key file they came from) of a run."""
    if keys is None or isinstance(keys, Mapping):
        return keys, None
    from canconsensus.network.keys import load_run_keys

    return load_run_keys(keys, scenario.graph.n_agents), Path(keys)


#: Where a step timeout means something (the argument or flag that runs one process per node).
STEP_TIMEOUT_ONLY = ("only with %s, whose nodes wait for each step's frames; in one "
                      "process the nodes run in lockstep")


def _simulate(
    scenario: Scenario, config: BusConfig, processes: bool, realtime: bool,
    step_timeout: float | None, work_dir: Path | None, log_paths: Sequence[Path],
    log_names: list[str] | None, keys: Keys = None,
) -> RunResult:
    if step_timeout is not None and not processes:
        raise ParameterError(f"step_timeout: {STEP_TIMEOUT_ONLY % 'processes=True'}")
    started = time.perf_counter()
    key_map, key_file = _key_material(keys, scenario)
    if processes:
        import tempfile

        # the nodes' result files go to the run folder, or to a folder of their own
        folder = (contextlib.nullcontext(str(work_dir)) if work_dir is not None
                  else tempfile.TemporaryDirectory(prefix="canconsensus-"))
        with folder as where, contextlib.ExitStack() as stack:
            if key_map is not None and key_file is None:  # the nodes read them from a file
                from canconsensus.network.keys import KeyRing, write_key_file

                secret = Path(stack.enter_context(tempfile.TemporaryDirectory()))
                key_file = secret / "keys.toml"
                write_key_file(key_file, KeyRing(dict(key_map)))
            sim, nodes = run_processes(scenario, Path(where), bus=config, realtime=realtime,
                                       log_paths=log_paths, step_timeout=step_timeout,
                                       key_file=key_file)
    else:
        sim, nodes = run_cosim(scenario, bus=config, realtime=realtime, log_paths=log_paths,
                               keys=key_map)
    summary = summarize(sim)
    traffic = nodes["logger"]["traffic"]
    summary.update(traffic)
    if log_names is not None:
        summary["logs"] = log_names
    if realtime and "sync_wall" in nodes["plant"]:
        summary["period_jitter_s"] = jitter_summary(
            nodes["plant"]["sync_wall"], sim.scenario.control_period_s
        )
    summary["wall_time_s"] = time.perf_counter() - started
    return RunResult(sim.scenario, sim.mode, sim.trajectory, summary,
                     nodes["logger"]["windowed_bits"])


def _bits_by_bus(
    scenario: Scenario, bits_by_class: Mapping[str, Sequence[int]]
) -> dict[str, list[int]] | None:
    """A run's wire bits per window and bus, where it has two (``can.plant_io =
    "separate"``: SENSOR and CMD on the plant bus); None on one bus."""
    if scenario.plant_io != "separate":
        return None
    out: dict[str, list[int]] = {}
    for kind, bits in bits_by_class.items():
        bus = out.setdefault(bus_for_class(kind), [0] * len(bits))
        for k, b in enumerate(bits):
            bus[k] += b
    return dict(sorted(out.items()))


#: The folder inside a run folder where a run writes summary.json, trajectory.csv and the
#: figures until it is done (then they are moved into the run folder, and it goes).
STAGING = ".canconsensus-partial"


@contextlib.contextmanager
def _interrupt_held() -> Iterator[None]:
    """Hold off Ctrl-C (SIGINT) for a few renames, then raise it if it came meanwhile.
    Only the main thread handles signals; elsewhere there is nothing to hold."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: came.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if came:
        raise KeyboardInterrupt


def partial_name(path: Path) -> Path:
    """Where a log is written until the run is done (the suffix picks the format)."""
    return path.with_name(f"{path.stem}.partial{path.suffix}")


def write_run(
    scenario: Scenario,
    out: Path,
    config: BusConfig | None = None,
    *,
    processes: bool = False,
    realtime: bool = False,
    step_timeout: float | None = None,
    log_formats: Sequence[str] | None = None,
    plots: bool = True,
    reference_loop: bool = False,
    keys: Keys = None,
) -> RunResult:
    """Run and write the run folder ``out`` as ``canconsensus run`` does.

    Logs are written under a partial name, the other files in a staging folder inside
    ``out`` (:data:`STAGING`), and all of them are moved into place when the run is done,
    with Ctrl-C held off for those few renames: a run that fails or is interrupted leaves
    the previous run's files alone (never half of each), takes its own partial ones away,
    and the folders it made, if they stayed empty. A later run into the same folder takes
    away the files of the earlier run that it does not write again, and nothing else.
    """
    created = first_missing(out)  # the top folder this run makes, if it makes one
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CanConsensusError(f"{out}: cannot create output folder: {exc}") from None
    started = time.perf_counter()
    log_paths: list[Path] = []
    partials: list[Path] = []
    staging = out / STAGING
    done = False
    try:
        shutil.rmtree(staging, ignore_errors=True)  # an earlier run killed before its end
        try:
            staging.mkdir()
        except OSError as exc:
            raise CanConsensusError(f"{out}: cannot write in the output folder: {exc}") from None
        # the workers import matplotlib while the run goes on, and draw after it
        with PlotPool() if plots else contextlib.nullcontext() as pool:
            if reference_loop:
                result = reference(scenario)
            else:
                formats = DEFAULT_LOG_FORMATS if log_formats is None else log_formats
                log_paths = [out / f"run.{fmt}" for fmt in dict.fromkeys(formats)]
                for path in log_paths:
                    if path.is_dir():
                        raise CanConsensusError(
                            f"{path}: is a folder; the run writes its log there")
                partials.extend(partial_name(path) for path in log_paths)
                result = _simulate(scenario, config or BusConfig(), processes, realtime,
                                   step_timeout, out, partials, [p.name for p in log_paths],
                                   keys)
                if pool is not None and result.windowed_bits is not None:
                    pool.bus_traffic(0.1, dict(result.windowed_bits),
                                     result._summary["bitrate"], staging,
                                     _bits_by_bus(scenario, result.windowed_bits))
            result._summary["wall_time_s"] = time.perf_counter() - started
            previous = previous_run_files(out)
            staged: list[Path] = []
            also = [p.name for p in log_paths]
            if processes and not reference_loop:
                also.append(NODES_FOLDER)
            write_run_outputs(result, staging, plots=pool if pool is not None else False,
                              written=staged, also=also)
        written: list[Path] = []
        with _interrupt_held():  # the whole run's files, or none of them
            for path in staged:
                written.append(path.replace(out / path.name))
            for final, partial in zip(log_paths, partials, strict=True):
                if partial.exists():
                    written.append(partial.replace(final))
        folders = [out / NODES_FOLDER] if NODES_FOLDER in also else []
        remove_stale_outputs(out, previous, [*written, *folders])
        done = True
        return result
    finally:
        for partial in partials:
            with contextlib.suppress(OSError):
                partial.unlink(missing_ok=True)
        shutil.rmtree(staging, ignore_errors=True)
        if created is not None and not done:  # folders this run made and never filled
            remove_empty_tree(created)


def replay(
    path: str | Path,
    dbc: str | Path | None = None,
    *,
    scenario: Scenario | str | Path | None = None,
    out: str | Path | None = None,
    plots: bool = False,
) -> ReplayResult:
    """Decode and measure a traffic log (``.mcap``, ``.log``, ``.asc``, ``.blf``, ...).

    Its ``summary()`` is what ``canconsensus replay`` writes: the live run's wire and
    accuracy figures, the damage of a damaged log, and more (docs/summary.md); with
    ``out``, that summary.json (and, with ``plots``, the plots) is written there.
    """
    from canconsensus.studies.replay import replay as _replay

    return ReplayResult(_replay(path, dbc=dbc, scenario=scenario, out_dir=out, plots=plots))


def sweep(
    scenario: Scenario | str | Path = "paper",
    out: str | Path = "canconsensus-out/sweep",
    *,
    jobs: int = 1,
    plots: bool = False,
    axes: Mapping[str, Sequence[Any]] | None = None,
    bus: str = "timed",
    **overrides: Any,
) -> Any:
    """A bandwidth-versus-accuracy sweep; the outcome's ``rows`` are results.csv's rows.

    ``axes`` are the grid's axes by the names of :class:`~canconsensus.studies.sweep.
    SweepGrid` (``quantizers``, ``state_bits``, ``periods``, ...); without any, the
    default grid runs. Points run on the timed bus at the scenario's bitrate, or on
    python-can's virtual bus (``bus="virtual"``).
    """
    from canconsensus.studies.sweep import build_grid, run_sweep

    sc = load_scenario(scenario, **overrides)
    return run_sweep(sc, build_grid(sc, dict(axes or {})), Path(out), jobs=jobs, plots=plots,
                     bus=bus)
