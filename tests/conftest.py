"""Shared fixtures: scenarios small enough for fast tests, and the one-line error checks."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from canconsensus.cli.main import main
from canconsensus.scenario.model import Scenario, load_scenario

#: stderr of a command -> its one line (no traceback)
OneLine = Callable[[str], str]
#: main()'s arguments -> (exit code, the one line it wrote to stderr)
MainLine = Callable[..., tuple[int, str]]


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
