"""Shared fixtures: scenarios small enough for fast tests, and the one-line error checks."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType

import pytest

from canconsensus.cli.main import main
from canconsensus.scenario.model import Scenario, load_scenario

#: stderr of a command -> its one line (no traceback)
OneLine = Callable[[str], str]
#: main()'s arguments -> (exit code, the one line it wrote to stderr)
MainLine = Callable[..., tuple[int, str]]
#: a script's path -> the script as a module
LoadScript = Callable[[Path], ModuleType]


def _one_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def one_line() -> OneLine:
    """The one line a failing command wrote to stderr; fails on a traceback or more lines."""
    return _one_line


@pytest.fixture
def main_line(capsys: pytest.CaptureFixture[str]) -> MainLine:
    """main() in this process: its exit code and the one line it wrote to stderr."""

    def call(*args: str) -> tuple[int, str]:
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse usage errors
            code = int(exc.code or 0)
        return code, _one_line(capsys.readouterr().err)

    return call


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_scenario("paper")


@pytest.fixture(scope="session")
def paper_short(paper: Scenario) -> Scenario:
    return paper.with_overrides(duration_s=3.0)


@pytest.fixture(scope="session")
def load_script() -> Iterator[LoadScript]:
    """A script of the repository (tools/*.py, setup.py) as module ``canconsensus_STEM``,
    not run as ``__main__``. It stays in sys.modules, where dataclasses look up the module
    of their annotations, until the session ends."""
    loaded: list[str] = []

    def load(path: Path) -> ModuleType:
        spec = importlib.util.spec_from_file_location(f"canconsensus_{path.stem}", path)
        assert spec is not None
        assert spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        loaded.append(spec.name)
        spec.loader.exec_module(module)
        return module

    yield load
    for name in loaded:
        sys.modules.pop(name, None)
