"""One OS process per node: spawn ``canconsensus node ...`` for each and collect results.

The nodes share nothing but the bus. On SocketCAN (``-i socketcan -c
vcan0``) they meet on the kernel's bus; where the kernel has none, and by
default, this module starts the loopback hub (:mod:`canconsensus.plugins.hub_server`,
bound to 127.0.0.1), which carries frames between processes as the virtual bus does
between buses in one (with ``--bus timed --realtime``: as a timed segment on the wall
clock), and every node connects to it with the ``hub`` interface.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from canconsensus.consensus.roles import node_name
from canconsensus.errors import CanConsensusError, NodeTimeoutError
from canconsensus.plugins.hub_server import TimedSpec
from canconsensus.scenario.model import Scenario
from canconsensus.sim.assemble import assemble
from canconsensus.sim.buses import BusConfig
from canconsensus.sim.reference import SimResult

__all__ = ["hub_server", "run_processes"]

LOOPBACK = "127.0.0.1"
#: In a paced run, how much lower than the plant's the other nodes' priority is (nice).
NODE_NICENESS = 5

#: The folder of the run folder that holds each node's result file and its stderr.
NODES_FOLDER = "nodes"


@contextlib.contextmanager
def hub_server(
    timeout: float = 20.0, timed: Mapping[str, TimedSpec] | None = None,
    log: Path | None = None,
) -> Iterator[str]:
    """The loopback hub on 127.0.0.1 (a free port), with the buses named in ``timed`` as
    timed segments on the wall clock; yields its ``HOST:PORT``. What the hub says on its
    stderr goes to ``log`` (or nowhere once it has started)."""
    cmd = [sys.executable, "-m", "canconsensus.plugins.hub_server", "--host", LOOPBACK]
    for name, spec in (timed or {}).items():
        rates = str(spec.bitrate) + ("" if spec.data_bitrate is None
                                     else f"/{spec.data_bitrate}")
        cmd += ["--timed", f"{name}={rates}"]
    with contextlib.ExitStack() as stack:
        # a file, never a pipe: a pipe nobody reads stops the hub once it is full
        if log is not None:
            err = stack.enter_context(log.open("w+", encoding="utf-8"))
        else:
            err = stack.enter_context(tempfile.TemporaryFile("w+", encoding="utf-8"))
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
        try:
            # it prints "hub listening on HOST:PORT" once it listens, or why it cannot
            assert proc.stdout is not None
            ready = selectors.DefaultSelector()
            ready.register(proc.stdout, selectors.EVENT_READ)
            line = proc.stdout.readline() if ready.select(timeout) else ""
            ready.close()
            if not line.startswith("hub listening on "):
                proc.kill()
                proc.wait()
                err.seek(0)
                said = [ln for ln in err.read().splitlines() if ln.strip()]
                why = said[-1] if said else f"no answer within {timeout:g} s"
                raise CanConsensusError(f"the loopback hub did not start: {why}")
            yield line.removeprefix("hub listening on ").strip()
        finally:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()


def _node_command(
    role: str, agent: int | None, scenario_file: Path, bus: BusConfig, out: Path,
    realtime: bool, log_paths: Sequence[Path], step_timeout: float | None = None,
    go: Path | None = None, start_timeout: float = 300.0, key_file: Path | None = None,
) -> tuple[list[str], Path, Path]:
    name = node_name(role, agent)
    result = out / f"{name}.json"
    ready = out / f"{name}.ready"
    cmd = [sys.executable, "-m", "canconsensus", "node", role]
    if agent is not None:
        cmd.append(str(agent))
    cmd += [str(scenario_file), "--result", str(result), "--ready", str(ready),
            "-i", bus.interface, "-c", str(bus.channel), "--start-timeout", repr(start_timeout)]
    if go is not None:
        cmd += ["--wait-for", str(go)]
    if bus.plant_channel is not None:
        cmd += ["--plant-channel", bus.plant_channel]
    if bus.bitrate is not None:
        cmd += ["-b", str(bus.bitrate)]
    if realtime:
        cmd.append("--realtime")
    if step_timeout is not None:
        cmd += ["--step-timeout", repr(step_timeout)]
    if key_file is not None and role not in ("logger", "attacker"):  # the attacker has none
        cmd += ["--keys", str(key_file)]
    for p in log_paths if role == "logger" else ():
        cmd += ["--log", str(p)]
    if role == "logger" and log_paths:
        cmd += ["--collect-faults", str(out)]  # the other nodes' injected faults, into MCAP
    return cmd, result, ready


def run_processes(
    scenario: Scenario,
    work_dir: Path,
    *,
    bus: BusConfig | None = None,
    realtime: bool = False,
    log_paths: Sequence[Path] = (),
    timeout: float = 600.0,
    step_timeout: float | None = None,
    start_timeout: float = 300.0,
    key_file: Path | None = None,
) -> tuple[SimResult, dict[str, Any]]:
    """Run every node as its own OS process; (result, node results).

    ``key_file`` holds the SecOC keys (each node but the logger reads it).

    ``start_timeout`` bounds how long the nodes may take to open their buses; ``timeout``
    how long the run may take after that.

    In virtual time a node can only tell a lost frame from a slow one by waiting:
    ``step_timeout`` (default 2 s; half a period with ``realtime``) is that wait, per
    missing frame, so runs with injected losses want a short one.
    """
    work_dir.mkdir(parents=True, exist_ok=True)
    nodes_dir = work_dir / NODES_FOLDER
    nodes_dir.mkdir(exist_ok=True)
    logs = nodes_dir / "stderr"  # each node's stderr, and the hub's
    logs.mkdir(exist_ok=True)
    # the scenario as the bus flags leave it (--bitrate, --fd, --data-bitrate): the nodes
    # read it from this file
    config, scenario = (bus or BusConfig()).agreed(scenario)
    scenario_file = nodes_dir / "scenario.toml"
    scenario_file.write_text(scenario.to_toml(), encoding="utf-8")
    # the mode's name: the bus the nodes meet on
    label = config.interface
    with contextlib.ExitStack() as stack:
        if config.interface in ("virtual", "timed"):
            # The in-process buses live in one process; the hub carries their frames
            # between processes, each node's bus one of its clients. A timed segment in
            # the hub runs on the wall clock (nobody drives its time), so it needs a
            # paced run.
            names = ["canconsensus"]
            if scenario.plant_io == "separate":
                names.append("canconsensus-plant")
            timed: dict[str, TimedSpec] = {}
            if config.interface == "timed":
                if not realtime:
                    raise CanConsensusError(
                        "--processes on the timed bus needs --realtime: a segment shared "
                        "by processes runs on the wall clock (in one process, without "
                        "--realtime, it runs in virtual time)")
                spec = TimedSpec(config.bitrate or scenario.bitrate,
                                 scenario.data_bitrate if scenario.fd else None)
                timed = dict.fromkeys(names, spec)
            else:
                label = "hub"
            address = stack.enter_context(hub_server(timed=timed, log=logs / "hub.txt"))
            channels = [f"{address}/{name}" for name in names]
            config = BusConfig("hub", channels[0], channels[1] if len(channels) > 1 else None,
                               config.bitrate, dict(config.kwargs))
        elif scenario.plant_io == "separate" and config.plant_channel is None:
            raise CanConsensusError(
                "plant_io = 'separate' needs --plant-channel (e.g. vcan1)")
        if scenario.secoc is not None and key_file is None:
            raise CanConsensusError("SecOC needs the nodes' keys: --keys FILE (made by "
                                    "canconsensus keys SCENARIO -o FILE)")
        attacker = [("attacker", None)] if scenario.attacks.active else []
        roles: list[tuple[str, int | None]] = [
            ("plant", None), *attacker, ("leader", None),
            *[("follower", i) for i in range(1, scenario.n_followers + 1)], ("logger", None),
        ]
        procs: dict[str, tuple[subprocess.Popen[bytes], Path]] = {}
        readies: dict[str, Path] = {}
        # Every node starts at once and says when its bus is open; the plant, the SYNC
        # master, opens the run only when all have (a node's start-up may take seconds on
        # a slow machine, and must not race the run).
        go = nodes_dir / "go"
        go.unlink(missing_ok=True)

        def spawn(role: str, agent: int | None) -> None:
            cmd, result, ready = _node_command(
                role, agent, scenario_file, config, nodes_dir, realtime, log_paths,
                step_timeout, go if role == "plant" else None, start_timeout, key_file,
            )
            name = result.stem
            for stale in (result, ready):
                stale.unlink(missing_ok=True)
            err = stack.enter_context((logs / f"{name}.txt").open("wb"))
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
            if realtime and role != "plant":
                # On a site each node has its own CPU; here they share the host's, and the
                # plant, the clock every node follows, must get its core when its step is
                # due (a niceness any user may raise; a shared 2-core host showed period
                # jitter p99 of 23 ms with equal priorities, 0.3 ms with this).
                with contextlib.suppress(ProcessLookupError):  # gone already: it says why
                    os.setpriority(os.PRIO_PROCESS, proc.pid, NODE_NICENESS)
            procs[name] = (proc, result)
            readies[name] = ready

        try:
            for role, agent in roles:
                spawn(role, agent)
            deadline = time.monotonic() + start_timeout
            while not all(ready.exists() for ready in readies.values()):
                for name, (proc, _) in procs.items():
                    if proc.poll() is not None and not readies[name].exists():
                        raise CanConsensusError(
                            f"node {name} exited early: {_said(logs, name)}"
                        )
                if time.monotonic() > deadline:
                    late = ", ".join(n for n, r in readies.items() if not r.exists())
                    raise NodeTimeoutError(
                        f"node(s) {late} did not open their bus within {start_timeout:g} s"
                    )
                time.sleep(0.02)
            go.touch()
            deadline = time.monotonic() + timeout
            for name, (proc, _) in procs.items():
                remaining = max(0.1, deadline - time.monotonic())
                try:
                    code = proc.wait(remaining)
                except subprocess.TimeoutExpired:
                    raise NodeTimeoutError(
                        f"node {name} still running after {timeout:g} s"
                    ) from None
                if code != 0:
                    raise CanConsensusError(f"node {name} failed: {_said(logs, name)}")
        finally:
            for proc, _ in procs.values():
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
        results = {name: json.loads(path.read_text("utf-8")) for name, (_, path) in procs.items()}
    return assemble(scenario, results, f"processes/{label}"), results


def _said(logs: Path, name: str) -> str:
    """The last line node ``name`` wrote to its stderr, and the hub's, if it said anything
    (a node whose hub went away only knows that it did)."""
    hub = logs / "hub.txt"
    said = _tail(logs / f"{name}.txt")
    if hub.is_file() and hub.stat().st_size:
        said += f" (the hub: {_tail(hub)})"
    return said


def _tail(path: Path) -> str:
    try:
        lines = [ln for ln in path.read_text("utf-8", "replace").splitlines() if ln.strip()]
    except OSError:
        return "no output"
    return lines[-1] if lines else "no output"
