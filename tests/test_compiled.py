"""The compiled hot path (mypyc) and its pure-Python fallback give the same outputs, bit for bit.

An editable install (the README's test command) is pure Python: these tests then check the
fallback's switch and skip the comparison with a reason. CI runs the whole suite a second
time on a wheel built the way ``pip install .`` builds it, where the comparison runs.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from canconsensus.compiled import HOT_PATH, PURE_PYTHON_ENV, compiled_modules

if TYPE_CHECKING:
    from conftest import LoadScript

ROOT = Path(__file__).resolve().parent.parent


def _env(*, pure: bool) -> dict[str, str]:
    """This environment, with the pure-Python switch set or cleared."""
    env = dict(os.environ)
    env.pop(PURE_PYTHON_ENV, None)
    if pure:
        env[PURE_PYTHON_ENV] = "1"
    return env


def _python(code: str, *, pure: bool) -> str:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True, env=_env(pure=pure), timeout=120).stdout.strip()


def test_setup_compiles_the_listed_modules(load_script: LoadScript) -> None:
    """setup.py reads HOT_PATH from compiled.py; every entry names a module with a source."""
    assert tuple(load_script(ROOT / "setup.py").hot_path()) == HOT_PATH
    for name in HOT_PATH:
        assert (ROOT / "src" / (name.replace(".", "/") + ".py")).exists(), name


def test_a_wheel_build_asks_for_what_mypyc_type_checks_against(
    monkeypatch: pytest.MonkeyPatch, load_script: LoadScript
) -> None:
    """tools/build_backend.py: mypy and every runtime dependency for a wheel build (pip's
    isolated environment has nothing else), neither with CANCONSENSUS_MYPYC=0."""
    import tomllib

    pytest.importorskip("setuptools")
    backend = load_script(ROOT / "tools" / "build_backend.py")
    # setuptools' own answer runs setup.py; ours is what it adds
    monkeypatch.setattr(backend.build_meta, "get_requires_for_build_wheel", lambda _: [])
    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text("utf-8"))["project"][
        "dependencies"]
    monkeypatch.delenv("CANCONSENSUS_MYPYC", raising=False)
    requires = backend.get_requires_for_build_wheel()
    assert backend.MYPY in requires
    assert set(dependencies) <= set(requires)
    monkeypatch.setenv("CANCONSENSUS_MYPYC", "0")
    assert not set(dependencies) & set(backend.get_requires_for_build_wheel())


def test_a_failed_compile_leaves_the_pure_python_package(
    tmp_path: Path, load_script: LoadScript
) -> None:
    """The build step that compiles: an extension that does not compile (here, on purpose)
    is a warning, and no extension of the set is left for the wheel."""
    pytest.importorskip("setuptools")
    from setuptools import Distribution, Extension

    setup = load_script(ROOT / "setup.py")
    setup.MODE = "auto"  # as a plain pip install (CI's CANCONSENSUS_MYPYC=1 would raise)
    good = tmp_path / "good.c"
    good.write_text('#include <Python.h>\nstatic struct PyModuleDef m = {PyModuleDef_HEAD_INIT, '
                    '"good"};\nPyMODINIT_FUNC PyInit_good(void) { return PyModule_Create(&m); }\n')
    broken = tmp_path / "broken.c"
    broken.write_text("#error this extension does not compile\n")
    dist = Distribution({"name": "demo", "ext_modules": [
        Extension("demo.good", [str(good)]), Extension("demo.broken", [str(broken)])]})
    command = setup.OptionalBuildExt(dist)
    command.build_lib = str(tmp_path / "lib")
    command.build_temp = str(tmp_path / "temp")
    command.ensure_finalized()
    command.run()
    assert command.extensions == []
    assert not [p for p in (tmp_path / "lib").rglob("*") if p.is_file()]


def test_a_build_takes_away_the_extensions_an_earlier_build_left(
    tmp_path: Path, load_script: LoadScript
) -> None:
    """build/lib keeps what earlier builds put there: a shim of a module no longer compiled
    (or every extension, in a pure build) must not reach the wheel, where it would import
    a shared library that lacks it."""
    import sysconfig

    setup = load_script(ROOT / "setup.py")
    suffix = sysconfig.get_config_var("EXT_SUFFIX")
    lib = tmp_path / "lib"
    files = {name: lib / name for name in (
        f"canconsensus__mypyc{suffix}", f"canconsensus/network/codec{suffix}",
        f"canconsensus/network/wire{suffix}", "canconsensus/network/wire.py",
        f"other/module{suffix}")}
    for path in files.values():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"")
    removed = setup.prune_stale_extensions(lib, ["canconsensus__mypyc",
                                                 "canconsensus.network.codec"])
    assert removed == [files[f"canconsensus/network/wire{suffix}"]]
    assert setup.prune_stale_extensions(lib, []) == [  # a pure build: none of ours stays
        files[f"canconsensus__mypyc{suffix}"], files[f"canconsensus/network/codec{suffix}"]]
    assert sorted(p.name for p in lib.rglob("*") if p.is_file()) == [
        f"module{suffix}", "wire.py"]


def test_pure_python_switch_imports_the_sources() -> None:
    """With CANCONSENSUS_PURE_PYTHON=1 no hot-path module comes from a C extension."""
    code = ("from canconsensus.compiled import compiled_modules; "
            "import canconsensus.sim.lockstep; print(len(compiled_modules()))")
    assert _python(code, pure=True) == "0"


@pytest.mark.slow
def test_version_says_whether_the_hot_path_is_compiled() -> None:
    code = "from canconsensus.cli.main import main; main(['--version'])"
    expected = "compiled (mypyc" if compiled_modules() else "pure Python"
    assert expected in _python(code, pure=False)
    assert _python(code, pure=True).endswith(
        f"hot path pure Python ({PURE_PYTHON_ENV}=1)")


@pytest.mark.slow
def test_compiled_and_pure_python_give_the_same_outputs(tmp_path: Path) -> None:
    """tools/golden.py (runs on both buses, faults, a sweep, every replay log) recorded once
    compiled and once from the sources: byte for byte the same."""
    if not compiled_modules():
        pytest.skip("this install is pure Python (editable, or built without a C compiler); "
                    "CI compares the paths on a compiled wheel")
    assert int(_python("from canconsensus.compiled import compiled_modules; "
                       "print(len(compiled_modules()))", pure=False)) == len(HOT_PATH)
    outputs = {}
    for pure in (False, True):
        out = tmp_path / ("pure" if pure else "compiled")
        subprocess.run([sys.executable, str(ROOT / "tools" / "golden.py"), str(out)],
                       check=True, env=_env(pure=pure), timeout=900)
        outputs[pure] = {p.relative_to(out): p.read_bytes()
                         for p in sorted(out.rglob("*")) if p.is_file()}
    assert outputs[False].keys() == outputs[True].keys()
    differ = [str(p) for p in outputs[False] if outputs[False][p] != outputs[True][p]]
    assert not differ, f"compiled and pure-Python outputs differ: {differ}"
