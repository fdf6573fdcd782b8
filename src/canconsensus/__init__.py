"""canconsensus: quantized leader-following consensus over CAN, co-simulated on python-can.

The public API (:mod:`canconsensus.api`) is loaded on first use, so that importing the
package (as python-can does for its plugins, the ``timed`` bus and the MCAP log format)
stays cheap::

    import canconsensus
    result = canconsensus.run("paper", duration_s=5.0)
    print(result.accuracy.final_position_error, result.traffic.bits_per_second)
"""

from __future__ import annotations

import os
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

try:
    __version__ = version("canconsensus")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0+unknown"

from canconsensus.compiled import PURE_PYTHON_ENV, prefer_source  # the standard library only

if os.environ.get(PURE_PYTHON_ENV) == "1":  # a compiled install, run from its sources
    prefer_source()

if TYPE_CHECKING:
    from canconsensus.api import design, load_scenario, reference, replay, run, sweep
    from canconsensus.report.summary import ReplayResult, RunResult, TrafficSummary
    from canconsensus.scenario.model import Scenario

_API = {
    "run": "canconsensus.api",
    "reference": "canconsensus.api",
    "replay": "canconsensus.api",
    "sweep": "canconsensus.api",
    "design": "canconsensus.api",
    "load_scenario": "canconsensus.api",
    "RunResult": "canconsensus.report.summary",
    "ReplayResult": "canconsensus.report.summary",
    "TrafficSummary": "canconsensus.report.summary",
    "Scenario": "canconsensus.scenario.model",
}

__all__ = ["ReplayResult", "RunResult", "Scenario", "TrafficSummary", "__version__", "design",
           "load_scenario", "reference", "replay", "run", "sweep"]


def __getattr__(name: str) -> Any:
    """The API on first use (PEP 562)."""
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'canconsensus' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
