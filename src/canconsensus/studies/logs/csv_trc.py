"""``.csv`` and ``.trc``: python-can's readers, which stop at the first bad line."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import can

from canconsensus.studies.logs.stream import LogStream, exc_line
from canconsensus.studies.logs.text import Lines, open_text


def read_csv_trc(path: Path, stream: LogStream) -> Iterator[can.Message]:
    cls = can.CSVReader if path.suffix.lower() == ".csv" else can.TRCReader
    with open_text(path) as fh:
        lines = Lines(fh)
        try:
            for msg in cls(lines):  # type: ignore[arg-type]
                stream.frames += 1
                yield msg
        except Exception as exc:  # python-can raises many types on a bad line
            stream.stop(f"unreadable line: {exc_line(exc)}", line=lines.lineno)
            return
        if lines.unterminated is not None:
            stream.stop("unterminated last line (cut-off recording); dropped",
                        line=lines.unterminated)
