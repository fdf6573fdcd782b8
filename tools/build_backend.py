"""The build backend: setuptools' own, plus what mypyc needs to type-check the hot path.

setup.py compiles the hot path with mypyc, which type-checks the compiled modules against
the packages they use (python-can, numpy, cantools, ...). In pip's isolated build
environment those are absent unless asked for, and mypy then takes them as ``Any``: the
build fails on ``type: ignore`` comments it no longer needs, and a build that went through
would not be the code the tests ran. So a wheel build asks for mypy and for the project's
own dependencies, read from pyproject.toml rather than typed a second time. Editable
installs and sdists are setuptools' alone (they compile nothing).
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any

from setuptools import build_meta
from setuptools.build_meta import (
    build_editable,
    build_sdist,
    build_wheel,
    get_requires_for_build_editable,
    get_requires_for_build_sdist,
    prepare_metadata_for_build_editable,
    prepare_metadata_for_build_wheel,
)

__all__ = [
    "build_editable",
    "build_sdist",
    "build_wheel",
    "get_requires_for_build_editable",
    "get_requires_for_build_sdist",
    "get_requires_for_build_wheel",
    "prepare_metadata_for_build_editable",
    "prepare_metadata_for_build_wheel",
]

PYPROJECT = Path(__file__).resolve().parent.parent / "pyproject.toml"
#: the mypy that compiles (mypyc ships with it)
MYPY = "mypy>=1.11"


def get_requires_for_build_wheel(config_settings: dict[str, Any] | None = None) -> list[str]:
    requires = build_meta.get_requires_for_build_wheel(config_settings)
    if os.environ.get("CANCONSENSUS_MYPYC") == "0":  # pure Python on purpose: nothing to check
        return requires
    project = tomllib.loads(PYPROJECT.read_text("utf-8"))["project"]
    return [*requires, MYPY, *project["dependencies"]]
