"""Shared fixtures: scenarios small enough for fast tests."""

from __future__ import annotations

import pytest

from canconsensus.scenario.model import Scenario, load_scenario


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_scenario("paper")


@pytest.fixture(scope="session")
def paper_short(paper: Scenario) -> Scenario:
    return paper.with_overrides(duration_s=3.0)
