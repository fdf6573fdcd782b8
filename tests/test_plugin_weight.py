"""The python-can plugins stay light (issue 14, item 5), and so does what every command
imports before it can do anything.

python-can loads every registered ``can.io.message_writer`` plugin on every
``can.Logger(...)`` call (and every ``can.io.message_reader`` plugin on every
``can.LogReader(...)``), whatever the suffix, and imports an interface plugin's
module on ``can.Bus(interface=...)``. canconsensus registers ``.mcap`` and
``timed`` and ``hub``, so everyone with it installed pays for what those modules import.
Each check runs in a fresh interpreter, since this test process has long since
imported numpy and the rest.
"""

from __future__ import annotations

import json
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import pytest

#: Modules (and their submodules) the plugins must not pull in.
HEAVY = (
    "numpy",
    "scipy",
    "matplotlib",
    "cantools",
    "canconsensus.scenario",
    "canconsensus.network.dbc",
)

#: What a child reports (those of these names its script defines).
_KEYS = ("loaded", "writer", "read_back", "reader_type", "bus_type", "bus_module", "decoded")

#: Appended to every child script: which of HEAVY it has loaded (the module or a submodule)
#: and its results, as JSON.
_REPORT = """
import json as _json
import sys as _sys
_heavy = {heavy!r}
loaded = sorted(
    h for h in _heavy
    if any(name == h or name.startswith(h + ".") for name in _sys.modules)
)
print(_json.dumps({{k: v for k, v in dict(globals()).items() if k in {keys!r}}}))
"""

_CHILDREN = {
    "logger_asc": """
import sys
import can
path = sys.argv[1] + "/x.asc"
logger = can.Logger(path)
writer = type(logger).__name__
logger.stop()
""",
    "logger_mcap": """
import sys
import can
path = sys.argv[1] + "/x.mcap"
logger = can.Logger(path)
writer = type(logger).__name__
logger.on_message_received(
    can.Message(timestamp=1.5, arbitration_id=0x123, data=b"\\x01\\x02\\x03", is_extended_id=False)
)
logger.stop()
reader = can.LogReader(path)
read_back = [
    [m.timestamp, m.arbitration_id, m.is_extended_id, list(m.data)] for m in reader
]
reader_type = type(reader).__name__
reader.stop()
""",
    "logger_mcap_dbc": """
import sys
import can
DBC = 'VERSION ""\\nBU_: A\\nBO_ 291 Gwcf: 2 A\\n SG_ Level : 0|16@1+ (1,0) [0|65535] "" A\\n'
path = sys.argv[1] + "/x.mcap"
logger = can.Logger(path, dbc_text=DBC)
writer = type(logger).__name__
logger.on_message_received(
    can.Message(timestamp=1.5, arbitration_id=0x123, data=b"\\x34\\x12", is_extended_id=False)
)
decoded = logger.decoded_count
logger.stop()
""",
    "bus_timed": """
import can
bus = can.Bus(interface="timed", channel="a")
bus_type = type(bus).__name__
bus_module = type(bus).__module__
bus.shutdown()
""",
    "bus_hub": """
import subprocess, sys
import can
hub = subprocess.Popen([sys.executable, "-m", "canconsensus.plugins.hub_server"],
                       stdout=subprocess.PIPE, text=True)
address = hub.stdout.readline().split()[-1]
bus = can.Bus(interface="hub", channel=address + "/a")
bus_type = type(bus).__name__
bus_module = type(bus).__module__
bus.shutdown()
hub.terminate()
hub.wait()
""",
    "hub_server": """
import canconsensus.plugins.hub_server
""",
    "bare_imports": """
import canconsensus
import canconsensus.plugins.hub
import canconsensus.plugins.mcap_log
import canconsensus.plugins.timedbus
import canconsensus.network.wire
""",
}


def _run_child(name: str, tmp_path: Path, heavy: tuple[str, ...] = HEAVY) -> dict[str, object]:
    """Run one child script in a fresh interpreter; return its report (which of ``heavy``
    it loaded, and its results)."""
    code = _CHILDREN[name] + _REPORT.format(heavy=heavy, keys=_KEYS)
    proc = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _require_entry_point(group: str, name: str) -> None:
    if not any(ep.name == name for ep in entry_points(group=group)):
        pytest.skip(f"canconsensus is not installed: no {group} entry point {name!r}")


def _assert_light(report: dict[str, object], what: str) -> None:
    loaded = report["loaded"]
    assert loaded == [], f"{what} imported heavy modules: {loaded}"


def test_logger_asc_does_not_import_heavy_modules(tmp_path: Path) -> None:
    _require_entry_point("can.io.message_writer", ".mcap")
    report = _run_child("logger_asc", tmp_path)
    assert report["writer"] == "ASCWriter"
    assert (tmp_path / "x.asc").is_file()
    _assert_light(report, 'can.Logger("x.asc")')


def test_logger_mcap_is_light_and_reads_back(tmp_path: Path) -> None:
    _require_entry_point("can.io.message_writer", ".mcap")
    _require_entry_point("can.io.message_reader", ".mcap")
    report = _run_child("logger_mcap", tmp_path)
    assert report["writer"] == "McapWriter"
    assert report["reader_type"] == "McapReader"
    _assert_light(report, 'can.Logger("x.mcap") and can.LogReader("x.mcap")')
    assert report["read_back"] == [[1.5, 0x123, False, [1, 2, 3]]]

    # A valid, complete MCAP file: magic at both ends, and the mcap library reads it.
    from mcap.reader import make_reader

    raw = (tmp_path / "x.mcap").read_bytes()
    magic = b"\x89MCAP0\r\n"
    assert raw.startswith(magic)
    assert raw.endswith(magic)
    with (tmp_path / "x.mcap").open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics is not None
        assert summary.statistics.message_count == 1
        topics = [channel.topic for _, channel, _ in reader.iter_messages()]
    assert topics == ["/can/frames"]


def test_logger_mcap_with_a_dbc_imports_cantools_but_nothing_of_the_simulation(
    tmp_path: Path
) -> None:
    """Decoding the signals it logs takes cantools and our packing, never numpy, scipy or
    the scenario and codec of a run: the run's log writer process starts lighter too."""
    _require_entry_point("can.io.message_writer", ".mcap")
    heavy = (*(h for h in HEAVY if h != "cantools"), "canconsensus.network.codec")
    report = _run_child("logger_mcap_dbc", tmp_path, heavy)
    assert report["writer"] == "McapWriter"
    assert report["decoded"] == 1
    _assert_light(report, 'can.Logger("x.mcap", dbc_text=...)')


def test_timed_bus_does_not_import_heavy_modules(tmp_path: Path) -> None:
    _require_entry_point("can.interface", "timed")
    report = _run_child("bus_timed", tmp_path)
    assert report["bus_type"] == "TimedBus"
    assert report["bus_module"] == "canconsensus.plugins.timedbus"
    _assert_light(report, 'can.Bus(interface="timed")')


def test_hub_bus_does_not_import_heavy_modules(tmp_path: Path) -> None:
    _require_entry_point("can.interface", "hub")
    report = _run_child("bus_hub", tmp_path)
    assert report["bus_type"] == "HubBus"
    assert report["bus_module"] == "canconsensus.plugins.hub"
    _assert_light(report, 'can.Bus(interface="hub")')


def test_hub_server_imports_light(tmp_path: Path) -> None:
    # every node of a --processes run waits on the hub's start
    _assert_light(_run_child("hub_server", tmp_path), "the hub server")


def test_plugin_modules_import_light(tmp_path: Path) -> None:
    report = _run_child("bare_imports", tmp_path)
    _assert_light(report, "import canconsensus{,.hub,.mcap_log,.timedbus,.wire}")



def _imported_by(statement: str, tmp_path: Path) -> list[str]:
    """The modules that ``statement`` imports in a fresh interpreter, beyond its start-up."""
    code = ("import json, sys\nbefore = set(sys.modules)\n" + statement + "\n"
            "print(json.dumps(sorted(set(sys.modules) - before)))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_the_command_line_imports_neither_mcap_nor_matplotlib(tmp_path: Path) -> None:
    """Every command (and every node process of a ``--processes`` run) imports the whole
    command line; mcap (about 27 ms) is for the processes that write or read MCAP, and
    matplotlib for those that draw."""
    imported = _imported_by("import canconsensus.cli.main", tmp_path)
    assert sorted({n.split(".")[0] for n in imported} & {"mcap", "matplotlib"}) == []


def test_the_console_script_imports_little_before_entry_can_catch_a_ctrl_c(
    tmp_path: Path,
) -> None:
    """What the console script imports before ``entry()`` runs (``from canconsensus.cli
    import entry``) is all a Ctrl-C can still interrupt with a traceback: the package and
    a few modules of the standard library, not importlib.metadata (65 ms, for the version
    string) or python-can."""
    imported = _imported_by("from canconsensus.cli import entry", tmp_path)
    assert "canconsensus.cli" in imported
    heavy = [name for name in imported if name == "importlib.metadata"
             or name.split(".")[0] in ("can", "cantools", "numpy", "scipy")]
    assert heavy == [], heavy
