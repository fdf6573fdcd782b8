"""``.asc``: python-can's ``ASCReader``, resumed after a line it cannot parse."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import can

from canconsensus.studies.logs.stream import LogStream
from canconsensus.studies.logs.text import Lines, open_text


class _ResumableASCReader(can.ASCReader):
    """python-can's ASCReader that can continue after a bad line without re-reading the header."""

    resume_from: can.ASCReader | None = None

    def _extract_header(self) -> None:
        if self.resume_from is None:
            super()._extract_header()
            return
        for name in ("base", "_converted_base", "start_time", "date", "timestamps_format",
                     "internal_events_logged"):
            if hasattr(self.resume_from, name):
                setattr(self, name, getattr(self.resume_from, name))


def read_asc(path: Path, stream: LogStream) -> Iterator[can.Message]:
    with open_text(path) as fh:
        lines = Lines(fh)
        reader = _ResumableASCReader(lines)  # type: ignore[arg-type]
        while True:
            try:
                for msg in reader:
                    stream.frames += 1
                    yield msg
                break
            except Exception as exc:  # a line ASCReader recognises but cannot parse
                stream.bad_line(lines.lineno, exc)
                previous = reader
                reader = _ResumableASCReader(lines)  # type: ignore[arg-type]
                reader.resume_from = previous
        if lines.unterminated is not None:
            stream.stop("unterminated last line (cut-off recording); dropped",
                        line=lines.unterminated)
        elif lines.begin_marker and not lines.end_marker:
            stream.note("no 'End TriggerBlock' line: the recording may be cut off")
