"""Damage-tolerant readers of captured traffic logs, one module per format.

:func:`read_log` yields the frames of a log (candump ``.log``, ``.asc``,
``.blf``, ``.csv``, ``.trc`` through python-can's readers, ``.mcap`` through
:class:`~canconsensus.plugins.mcap_log.McapReader`) and never raises on a damaged
file: it yields every frame it can trust and records in
:attr:`LogStream.damage` where and why it stopped or what it skipped.

Damage policy, per format
-------------------------
candump ``.log``
    Lines are independent, so a garbage line (one python-can's
    ``CanutilsLogReader`` raises on, or one that is not UTF-8) is **skipped
    and counted**; the first bad line's number is reported. An unterminated
    last line is a cut-off recording: it is dropped (its payload may be cut)
    and reported as truncation at that line.
``.asc``
    python-can's ``ASCReader`` ignores lines it does not recognise as frames
    (comments, statistics, events: legal ASC content). A line it does
    recognise but cannot parse is skipped and counted like a candump garbage
    line, and reading resumes with the next line. An unterminated last line is
    dropped as truncation; a missing ``End TriggerBlock`` is reported too.
``.csv`` / ``.trc``
    python-can's readers re-read their header on every start, so they cannot
    resume: reading **stops** at the first bad line, which is reported.
``.blf``
    Objects are checked before python-can's ``BLFReader`` parses them: a
    container whose header is damaged or cut off, a zlib stream that does not
    inflate, and an inner object whose size is impossible (python-can loops
    for ever on an object of size zero) end the read at that object, whose
    byte offset is reported. Frames before it are yielded.
``.mcap``
    :class:`~canconsensus.plugins.mcap_log.McapReader` yields every frame of every
    complete chunk; its ``damaged`` note (with the byte offset) is reported.


The modules
-----------
:mod:`.stream` (:class:`LogStream`, :class:`Damage`), :mod:`.reader` (:func:`read_log`,
the reader by suffix), :mod:`.text` (what the text readers share), and a reader per
format: :mod:`.candump`, :mod:`.asc`, :mod:`.csv_trc`, :mod:`.blf`, :mod:`.mcap_file`.
"""

from __future__ import annotations

from canconsensus.studies.logs.reader import LOG_SUFFIXES, read_log
from canconsensus.studies.logs.stream import Damage, LogStream

__all__ = ["LOG_SUFFIXES", "Damage", "LogStream", "read_log"]
