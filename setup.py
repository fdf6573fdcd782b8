"""Build hook: the node hot path compiled with mypyc where the machine can, else pure Python.

Everything else about the package is in pyproject.toml. The modules listed in
``src/canconsensus/compiled.py`` are compiled when a wheel is built (``pip install .``,
``pip wheel .``). The ``.py`` sources always ship beside the extensions, so:

* no C compiler, or mypy missing: a warning, and the install is pure Python;
* ``CANCONSENSUS_MYPYC=0``: pure Python, on purpose;
* ``CANCONSENSUS_MYPYC=1``: compiled, or the build fails (CI uses it to be sure);
* editable installs (``pip install -e .``) stay pure: extensions built into the source
  tree would shadow every later edit of the ``.py`` files.

setuptools has no optional-build switch that covers mypyc's shared library and its shims
together, hence :class:`OptionalBuildExt`: all of them, or none.
"""

from __future__ import annotations

import ast
import os
import sys
import sysconfig
from pathlib import Path

from setuptools import setup
from setuptools.command.build_ext import build_ext
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
MODE = os.environ.get("CANCONSENSUS_MYPYC", "auto")
#: the commands that build a wheel's contents (metadata-only and editable ones do not)
BUILDS = {"bdist_wheel", "build", "build_ext", "install"}


def hot_path() -> list[str]:
    """HOT_PATH of canconsensus.compiled, read without importing the package."""
    tree = ast.parse((HERE / "src/canconsensus/compiled.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", "") == "HOT_PATH":
            return list(ast.literal_eval(node.value))
    raise RuntimeError("src/canconsensus/compiled.py has no HOT_PATH")


def warn(message: str) -> None:
    print(f"canconsensus build: {message}", file=sys.stderr)


def extensions() -> list:
    if MODE == "0" or not BUILDS.intersection(sys.argv[1:]):
        return []
    try:
        from mypyc.build import mypycify
    except ImportError:
        if MODE == "1":
            raise
        warn("mypy is not installed; the hot path stays pure Python")
        return []
    paths = ["src/" + name.replace(".", "/") + ".py" for name in hot_path()]
    try:
        return mypycify(paths, opt_level="3", debug_level="0", group_name="canconsensus")
    except Exception as exc:  # a mypyc that rejects the code: the fallback is still whole
        if MODE == "1":
            raise
        warn(f"mypyc failed ({exc}); the hot path stays pure Python")
        return []


def prune_stale_extensions(build_lib: Path, names: list[str]) -> list[Path]:
    """Take away the extension files of ours in ``build_lib`` that this build does not make.

    setuptools copies into build/lib and never empties it, and a wheel takes all it holds:
    a build after one that compiled more modules (or any, then ``CANCONSENSUS_MYPYC=0``)
    would ship the earlier build's shims, which import a shared library that no longer
    has them. Returns what it removed.
    """
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    keep = {build_lib.joinpath(*name.split(".")[:-1], name.split(".")[-1] + suffix)
            for name in names}
    found = [*build_lib.glob("canconsensus__mypyc*"), *build_lib.glob("canconsensus/**/*")]
    stale = [p for p in found if p.suffix in (".so", ".pyd") and p.is_file() and p not in keep]
    for path in stale:
        path.unlink()
    return stale


class PruningBuildPy(build_py):
    """build_py (the first step of every build) that first prunes stale extensions."""

    def run(self) -> None:
        names = [ext.name for ext in self.distribution.ext_modules or []]
        for path in prune_stale_extensions(Path(self.build_lib), names):
            warn(f"removed {path}, left by an earlier build")
        super().run()


class OptionalBuildExt(build_ext):
    """Build every extension or none: a compiler error leaves the pure-Python package."""

    def run(self) -> None:
        if self.inplace or getattr(self, "editable_mode", False):
            warn("editable install: the hot path stays pure Python")
            self.extensions = []
            return
        try:
            super().run()
        except Exception as exc:
            if MODE == "1":
                raise
            warn(f"compiling failed ({exc}); the hot path stays pure Python")
            for ext in self.extensions:
                Path(self.get_ext_fullpath(ext.name)).unlink(missing_ok=True)
            self.extensions = []


if __name__ == "__main__":  # as setuptools runs it (the tests import hot_path() alone)
    setup(ext_modules=extensions(),
          cmdclass={"build_ext": OptionalBuildExt, "build_py": PruningBuildPy})
