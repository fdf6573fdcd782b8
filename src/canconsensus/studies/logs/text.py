"""What the readers of text logs share: opening a file, and lines that hold back a cut-off
last line."""

from __future__ import annotations

import io
from pathlib import Path


def open_text(path: Path) -> io.TextIOWrapper:
    # Not-UTF-8 bytes become U+FFFD, so such a line fails to parse and is counted.
    return path.open("r", encoding="utf-8", errors="replace", newline=None)



class Lines:
    """A line iterator over a text file that counts lines and holds back a cut-off last line."""

    def __init__(self, fh: io.TextIOWrapper) -> None:
        self._it = iter(fh)
        self.lineno = 0
        self.unterminated: int | None = None
        self.end_marker = False
        self.begin_marker = False

    def __iter__(self) -> Lines:
        return self

    def __next__(self) -> str:
        line = next(self._it)
        self.lineno += 1
        if line[-1:] != "\n":
            self.unterminated = self.lineno
            raise StopIteration
        head = line.lstrip()[:16].lower()
        if head.startswith("end triggerblock"):
            self.end_marker = True
        elif head.startswith("begin triggerbl"):
            self.begin_marker = True
        return line

    def __bool__(self) -> bool:
        return True

    def close(self) -> None:
        """python-can's readers close their file at the end; the file is closed by us."""
