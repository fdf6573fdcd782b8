"""Writing files so that no reader ever sees half of one: atomic replace, JSON; and
reading TOML with a one-line error.

Each file is written under a temporary name and renamed into place, so a folder never
holds a half-written file; a file already there is replaced only once its successor is
complete. Symbolic links are followed, FIFOs and devices written into.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tomllib
from pathlib import Path
from typing import Any

from canconsensus.errors import first_line

__all__ = ["first_missing", "loads_toml", "remove_empty_tree", "replace_text", "write_json"]


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def replace_text(path: Path, text: str) -> None:
    """Write a whole text file so that no reader ever sees half of it.

    A regular file (or a new one) is written under a temporary name beside it and
    renamed into place. A symbolic link is followed: its target is replaced, the link
    stays. A FIFO, a device (``/dev/stdout``) or a socket is written into directly, as
    a shell redirection would: renaming over it would put a regular file in its place.
    """
    if _is_open_descriptor(path):
        # /dev/stdout, /dev/fd/3: a file the shell opened for us, with the mode it chose
        # (``>>`` appends). Reopened for appending, writes land where the shell's would.
        with path.open("a", encoding="utf-8") as fh:
            fh.write(text)
        return
    if path.exists() and not path.is_file() and not path.is_dir():  # stat follows links
        with path.open("w", encoding="utf-8") as fh:
            fh.write(text)
        return
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
    except BaseException:  # a Ctrl-C too: no half-written file left beside it
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise


def _is_open_descriptor(path: Path) -> bool:
    """Whether ``path`` names a descriptor of this process (Linux: /dev/fd -> /proc/self/fd)."""
    text = str(path)
    if text in ("/dev/stdout", "/dev/stderr") or text.startswith(("/dev/fd/", "/proc/self/fd/")):
        return True
    return path.is_symlink() and os.path.realpath(path).startswith("/proc/")


def write_json(path: Path, data: Any) -> None:
    replace_text(path, json.dumps(_clean(data), indent=2, sort_keys=False) + "\n")


def loads_toml(text: str, where: str, error: type[Exception]) -> dict[str, Any]:
    """``text`` parsed as TOML; malformed, it raises ``error`` with one line naming
    ``where`` (``WHERE: not valid TOML: ...``)."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{where}: not valid TOML: {first_line(exc)}") from None
    except RecursionError:  # tomllib parses nested arrays and tables by recursion
        raise error(f"{where}: not valid TOML: nested too deeply") from None


def first_missing(path: Path) -> Path | None:
    """The outermost folder of ``path`` that does not exist yet (None: it exists)."""
    missing = None
    for folder in (path, *path.parents):
        if folder.exists():
            break
        missing = folder
    return missing


def remove_empty_tree(top: Path) -> None:
    """Remove ``top`` and the folders under it, deepest first, as far as they are empty."""
    folders = sorted((p for p in top.rglob("*") if p.is_dir() and not p.is_symlink()),
                     key=lambda p: len(p.parts), reverse=True)
    for folder in [*folders, top]:
        with contextlib.suppress(OSError):
            folder.rmdir()  # only if empty
