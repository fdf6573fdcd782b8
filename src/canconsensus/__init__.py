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
from typing import TYPE_CHECKING, Any

from canconsensus.compiled import PURE_PYTHON_ENV, prefer_source  # the standard library only

if os.environ.get(PURE_PYTHON_ENV) == "1":  # a compiled install, run from its sources
    prefer_source()

#: The installed distribution's version, looked up on first use (see ``__getattr__``).
__version__: str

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


def _version() -> str:
    # importlib.metadata takes some 65 ms to import: the console script imports this
    # package before ``canconsensus.cli.entry`` can catch a Ctrl-C, and a notebook's
    # ``import canconsensus`` need not pay it either.
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("canconsensus")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "0+unknown"


def __getattr__(name: str) -> Any:
    """``__version__`` and the API on first use (PEP 562)."""
    if name == "__version__":
        globals()[name] = value = _version()
        return value
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'canconsensus' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
