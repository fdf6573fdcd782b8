"""The layout holds what docs/architecture.md says: subpackages in dependency order."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_import_linter_contracts_are_kept() -> None:
    """pyproject.toml's [tool.importlinter] contracts: the layers, the shared helpers and
    the math free of I/O libraries."""
    lint = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    if lint is None:
        pytest.skip("import-linter is not installed (it is in the test dependency group)")
    proc = subprocess.run([lint, "--no-cache"], capture_output=True, text=True, cwd=ROOT,
                          timeout=300, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr
    assert "3 kept, 0 broken" in proc.stdout


def test_every_subpackage_is_in_a_layer() -> None:
    """A new subpackage must be placed in the layers contract, not left outside it."""
    import tomllib

    config = tomllib.loads((ROOT / "pyproject.toml").read_text("utf-8"))
    layers = set(config["tool"]["importlinter"]["contracts"][0]["layers"])
    package = ROOT / "src" / "canconsensus"
    subpackages = {f"canconsensus.{p.name}" for p in package.iterdir()
                   if p.is_dir() and (p / "__init__.py").exists()}
    modules = {f"canconsensus.{p.stem}" for p in package.glob("*.py")}
    assert subpackages <= layers, subpackages - layers
    # top-level modules: the package's face and the shared helpers, nothing else
    assert modules == {"canconsensus.__init__", "canconsensus.__main__", "canconsensus.api",
                       "canconsensus.compiled", "canconsensus.errors", "canconsensus.files"}
