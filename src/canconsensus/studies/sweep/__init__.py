"""Bandwidth-versus-accuracy sweeps: a grid of scenarios, each run over CAN.

Every point of a sweep is one full co-simulation over CAN, on the timed bus at the
scenario's bitrate by default or on python-can's virtual bus
(:func:`canconsensus.sim.lockstep.run_cosim`, never the bus-free reference), so its
bits per second are bits on the wire, stuffing included.

The axes
--------
* ``quantizers``: input quantizer kinds (``adaptive``, ``dynamic-uniform``,
  ``logarithmic``, ``uniform``, ``hysteresis``) and the pseudo-kind
  ``float32``: the naive baseline, states as plain 32-bit floats
  (``states.coding = "float32"``) with the scenario's own input quantizer.
* ``state_bits``: width of both state codewords (position and velocity) of
  the differential coding. The codeword steps scale with the width so that
  the codeword *range* stays the scenario's own:
  ``step = scenario_step * 2**(scenario_bits - bits)`` (for the paper
  scenario, 12 bits at 1 mm: ``step = 0.001 * 2**(12 - bits)``). It does not
  apply to ``float32`` points. ``None`` (the value when the axis is not
  swept) keeps the scenario's own position and velocity codewords. Each row
  reports ``state_bits`` and ``velocity_bits`` (the state codewords) apart
  from ``input_bits``, the input codeword of the CMD frame.
* ``periods``: the control period h (s), i.e. the message rate.
* ``seeds``: the scenario seed. It seeds the fault injection only: without
  faults (``loss``), seeds give identical figures.
* ``event_triggered``: event-triggered STATE transmission on or off
  (``states.event_triggered``: a frame whose innovation codewords are both
  zero is not sent, but for heartbeats). float32 points never use it.
* ``omegas``: the input quantizer's uniform step omega (``quantizer.omega``;
  it also changes the zoom design, psi and pi).
* ``input_bits``: the width of the input codeword (the CMD frame's ``Q``),
  apart from the state codewords: each width runs the finest omega whose
  codebook fits it (:func:`canconsensus.consensus.quantizers.omega_for_bits`; the
  quantizers with a uniform part only). It sets omega, so it and ``omegas``
  are not swept together.
* ``followers``: the number of followers N, by
  :func:`canconsensus.scenario.with_followers`: the paper's graph,
  generalised (the leader talks to followers 1 and N, followers i and i + 1
  are linked both ways); the initial states repeat the scenario's own
  lists. The scenario's own N leaves it unchanged. Longer chains need a
  wider quantizer range M for the zoom design (an error says so).
* ``loss``: the probability that a STATE frame is lost
  (``faults.loss_state``, as ``canconsensus run --loss``); the losses are
  drawn from the scenario seed, so with loss the seeds axis matters.
* ``can``: ``classic`` or ``fd`` (``can.fd``): the same codewords in classic
  CAN or CAN FD frames.
* ``data_bitrate``: CAN FD's data-phase bitrate (``can.data_bitrate``);
  classic points ignore it (one classic point, however many data bitrates).
* ``secoc``: SecOC off or on (``protection.secoc``): on, every frame carries a
  MAC and a freshness value after its payload (the scenario's own widths, else
  24 and 8 bits, as ``run --secoc``). SecOC needs CAN FD, so an on point always
  runs FD: with ``can`` classic and fd, off and on give classic-off, fd-off and
  fd-on; ``can`` classic alone with on is an error; without a ``can`` axis on a
  classic scenario every point runs FD (:func:`build_grid`). A point's keys are
  drawn from its seed (:func:`~canconsensus.studies.sweep.point.study_keys`), so
  its row is reproducible bit for bit; they are study keys, not secret.
  :mod:`~canconsensus.studies.sweep.secoc_cost` pairs each on point with its off
  twin: the bits per second and bus time authentication adds at equal accuracy.

The Pareto front, the headline and the plot rank the points on an x axis
(:data:`~canconsensus.studies.sweep.point.X_AXES`): ``bits``, bits per second
on the wire (the default), or ``bus-load``, the share of time on the wire
(``bus_time_s / wire_duration_s``; with FD's two bitrates bits alone no
longer give time).

A point is identified by a stable hash of the scenario it runs (every
parameter, after the overrides), so two grid entries that run the same
scenario are one point, and a point's result file ``points/<id>.json``
stays valid across reruns: a rerun skips every point that has one.

The package, one concern per module
-----------------------------------
* :mod:`~canconsensus.studies.sweep.grid`: the axes, the points and the scenario each runs;
* :mod:`~canconsensus.studies.sweep.study`: the TOML study file;
* :mod:`~canconsensus.studies.sweep.point`: a point's id, its run over CAN and its row;
* :mod:`~canconsensus.studies.sweep.storage`: the point files, from which a rerun resumes;
* :mod:`~canconsensus.studies.sweep.executors`: in this process, a local pool, or Dask;
* :mod:`~canconsensus.studies.sweep.progress`: the progress line;
* :mod:`~canconsensus.studies.sweep.run`: :func:`run_sweep`, which ties them together;
* :mod:`~canconsensus.studies.sweep.headline`, :mod:`~canconsensus.studies.sweep.front`,
  :mod:`~canconsensus.studies.sweep.plot` and :mod:`~canconsensus.studies.sweep.results`:
  the headline, the Pareto front and its table, the plot, and the result files;
* :mod:`~canconsensus.studies.sweep.secoc_cost`: what SecOC adds, pair by pair.
"""

from __future__ import annotations

# The names of __all__, and (as X as X) the others that code imported from the one module.
from canconsensus.studies.sweep.executors import default_jobs as default_jobs
from canconsensus.studies.sweep.front import front_rows, front_table
from canconsensus.studies.sweep.grid import (
    CAN_MODES,
    DATA_BITRATE_RANGE,
    SWEEP_KINDS,
    SweepGrid,
    SweepPoint,
    default_grid,
    point_scenario,
    scenario_grid,
)
from canconsensus.studies.sweep.grid import FLOAT32 as FLOAT32
from canconsensus.studies.sweep.grid import build_grid as build_grid
from canconsensus.studies.sweep.headline import DEFAULT_TARGET_ERROR, headline, headline_text
from canconsensus.studies.sweep.plot import plot_pareto
from canconsensus.studies.sweep.point import BACKBONE_KEY as BACKBONE_KEY
from canconsensus.studies.sweep.point import BACKBONE_LOAD_KEY as BACKBONE_LOAD_KEY
from canconsensus.studies.sweep.point import BUS_LOAD_KEY as BUS_LOAD_KEY
from canconsensus.studies.sweep.point import COST_KEY as COST_KEY
from canconsensus.studies.sweep.point import (
    DEFAULT_BUS,
    DEFAULT_X,
    SWEEP_BUSES,
    X_AXES,
    run_point,
)
from canconsensus.studies.sweep.point import ERROR_KEY as ERROR_KEY
from canconsensus.studies.sweep.point import point_id as point_id
from canconsensus.studies.sweep.results import SweepOutcome, write_results
from canconsensus.studies.sweep.results import columns as columns
from canconsensus.studies.sweep.results import write_csv as write_csv
from canconsensus.studies.sweep.run import run_sweep
from canconsensus.studies.sweep.secoc_cost import secoc_cost, secoc_cost_text
from canconsensus.studies.sweep.study import load_base as load_base
from canconsensus.studies.sweep.study import load_study

__all__ = [
    "CAN_MODES",
    "DATA_BITRATE_RANGE",
    "DEFAULT_BUS",
    "DEFAULT_TARGET_ERROR",
    "DEFAULT_X",
    "SWEEP_BUSES",
    "SWEEP_KINDS",
    "X_AXES",
    "SweepGrid",
    "SweepOutcome",
    "SweepPoint",
    "default_grid",
    "front_rows",
    "front_table",
    "headline",
    "headline_text",
    "load_study",
    "plot_pareto",
    "point_scenario",
    "run_point",
    "run_sweep",
    "scenario_grid",
    "secoc_cost",
    "secoc_cost_text",
    "write_results",
]
