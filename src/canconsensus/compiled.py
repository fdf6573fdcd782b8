"""Which modules of the node hot path run compiled (mypyc) in this install.

A wheel built where a C compiler and mypy are at hand (``pip install .``) carries these
modules twice: as C extensions, which Python imports first, and as the same ``.py`` source,
the pure-Python fallback. Both give the same frames and trajectories bit for bit (the test
suite runs on both). ``setup.py`` reads :data:`HOT_PATH` from this file, so the list lives
in one place.

``CANCONSENSUS_PURE_PYTHON=1`` in the environment makes a compiled install run its ``.py``
sources instead (:func:`prefer_source`, installed by the package's ``__init__``), so that
one install can compare both paths.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from collections.abc import Sequence
from importlib.machinery import EXTENSION_SUFFIXES, ModuleSpec, PathFinder, SourceFileLoader
from pathlib import Path
from types import ModuleType

__all__ = ["HOT_PATH", "PURE_PYTHON_ENV", "compiled_modules", "describe", "prefer_source"]

#: set to 1: import the hot path's ``.py`` sources even where C extensions are installed
PURE_PYTHON_ENV = "CANCONSENSUS_PURE_PYTHON"

#: the modules mypyc compiles: what every frame of a run goes through
HOT_PATH: tuple[str, ...] = (
    "canconsensus.consensus.hanging_point",
    "canconsensus.consensus.law",
    "canconsensus.consensus.quantizers",
    "canconsensus.consensus.statecodec",
    "canconsensus.consensus.zoom",
    "canconsensus.network.codec",
    "canconsensus.network.e2e",
    "canconsensus.network.traffic",
    "canconsensus.plugins.segment",
    "canconsensus.sim.nodes.base",
    "canconsensus.sim.nodes.controller",
    "canconsensus.sim.nodes.plant",
    "canconsensus.sim.roles",
    "canconsensus.sim.timed_lockstep",
)


def compiled_modules() -> tuple[str, ...]:
    """The modules of :data:`HOT_PATH` that this interpreter imports as C extensions (found,
    not imported: only their packages' ``__init__`` files run)."""
    out = []
    for name in HOT_PATH:
        spec = importlib.util.find_spec(name)
        if spec is not None and (spec.origin or "").endswith(tuple(EXTENSION_SUFFIXES)):
            out.append(name)
    return tuple(out)


def describe() -> str:
    """One line for ``canconsensus --version``: compiled, or pure Python and why."""
    n = len(compiled_modules())
    if n:
        return f"hot path compiled (mypyc, {n} of {len(HOT_PATH)} modules)"
    forced = os.environ.get(PURE_PYTHON_ENV) == "1"
    return f"hot path pure Python{f' ({PURE_PYTHON_ENV}=1)' if forced else ''}"


class _SourceFirst:
    """A meta path finder that loads the hot path's modules from their ``.py`` files."""

    @staticmethod
    def find_spec(name: str, path: Sequence[str] | None = None,
                  target: ModuleType | None = None) -> ModuleSpec | None:
        if name not in HOT_PATH:
            return None
        spec = PathFinder.find_spec(name, path)
        if spec is None or spec.origin is None:
            return None
        source = Path(spec.origin).with_name(name.rpartition(".")[2] + ".py")
        if not source.exists():
            return None
        loader = SourceFileLoader(name, str(source))
        return importlib.util.spec_from_file_location(name, source, loader=loader)


def prefer_source() -> None:
    """From now on, import the modules of :data:`HOT_PATH` from their ``.py`` sources."""
    if not any(isinstance(f, _SourceFirst) for f in sys.meta_path):
        sys.meta_path.insert(0, _SourceFirst())
