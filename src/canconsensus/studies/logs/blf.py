"""``.blf``: python-can's ``BLFReader`` with every object checked before it is parsed."""

from __future__ import annotations

import zlib
from collections.abc import Generator, Iterator
from pathlib import Path
from typing import Any

import can
from can.io import blf as _blf

from canconsensus.studies.logs.stream import LOG, LogStream, exc_line

_OBJ_BASE = _blf.OBJ_HEADER_BASE_STRUCT
_OBJ_BASE_SIZE = _OBJ_BASE.size
_CONTAINER = _blf.LOG_CONTAINER_STRUCT
#: Smallest plausible size of an inner object, by object type, after the base header.
_OBJ_MIN_BODY = {
    _blf.CAN_MESSAGE: _blf.CAN_MSG_STRUCT.size,
    _blf.CAN_MESSAGE2: _blf.CAN_MSG_STRUCT.size,
    _blf.CAN_ERROR_EXT: _blf.CAN_ERROR_EXT_STRUCT.size,
    _blf.CAN_FD_MESSAGE: _blf.CAN_FD_MSG_STRUCT.size,
    _blf.CAN_FD_MESSAGE_64: _blf.CAN_FD_MSG_64_STRUCT.size,
}
_OBJ_HEADER_EXTRA = {1: _blf.OBJ_HEADER_V1_STRUCT.size, 2: _blf.OBJ_HEADER_V2_STRUCT.size}
#: No object inside a container is this large; a bigger size field is corruption.
_OBJ_MAX_SIZE = 16 * 2**20


class _BadBlfObjectError(Exception):
    def __init__(self, position: int, reason: str) -> None:
        super().__init__(reason)
        self.position = position
        self.reason = reason


def _first_bad_object(data: bytes) -> tuple[int, str] | None:
    """Walk the inner objects as python-can's ``_parse_data`` will; the first impossible one.

    Returns ``(position, reason)`` of the first object python-can would
    mis-parse or loop on, or None when every complete object is sound (an
    incomplete last object is a tail continued in the next container).
    """
    pos = 0
    end = len(data)
    find = data.find
    unpack = _OBJ_BASE.unpack_from
    while True:
        found = find(b"LOBJ", pos, pos + 8)
        if found < 0:
            if pos + 8 > end:
                return None
            return pos, "no object signature where the next object should start"
        pos = found
        if pos + _OBJ_BASE_SIZE > end:
            return None
        _, _, version, size, obj_type = unpack(data, pos)
        minimum = _OBJ_BASE_SIZE + _OBJ_HEADER_EXTRA.get(version, 0)
        minimum += _OBJ_MIN_BODY.get(obj_type, 0) if version in _OBJ_HEADER_EXTRA else 0
        if size < minimum:
            return pos, f"object of type {obj_type} claims {size} bytes (at least {minimum})"
        if size > _OBJ_MAX_SIZE:
            return pos, f"object of type {obj_type} claims {size} bytes"
        if pos + size > end:
            return None
        pos += size


class _GuardedBLFReader(_blf.BLFReader):
    """python-can's BLFReader with every object checked before it is parsed.

    The object parsing (``_parse_container``/``_parse_data``) is python-can's;
    only the walk over container objects is redone here, so that a cut-off or
    corrupt container, and an inner object python-can would loop on, end
    the read at a known byte offset instead of hanging or raising.
    """

    def __init__(self, file: Any, stream: LogStream) -> None:
        super().__init__(file)
        self._stream = stream
        self._container_offset = 0

    def _parse_data(self, data: bytes) -> Iterator[can.Message]:
        bad = _first_bad_object(data)
        if bad is None:
            yield from super()._parse_data(data)
            return
        yield from super()._parse_data(data[: bad[0]])
        raise _BadBlfObjectError(*bad)

    def __iter__(self) -> Generator[can.Message, None, None]:
        stream = self._stream
        fh = self.file
        size = Path(fh.name).stat().st_size if hasattr(fh, "name") else None
        try:
            while True:
                offset = fh.tell()
                self._container_offset = offset
                head = fh.read(_OBJ_BASE_SIZE)
                if not head:
                    break
                if len(head) < _OBJ_BASE_SIZE:
                    stream.stop("object header cut off", offset=offset)
                    return
                signature, _, _, obj_size, obj_type = _OBJ_BASE.unpack(head)
                if signature != b"LOBJ":
                    stream.stop("no object signature (LOBJ)", offset=offset)
                    return
                if obj_size < _OBJ_BASE_SIZE:
                    stream.stop(f"object claims {obj_size} bytes", offset=offset)
                    return
                body = fh.read(obj_size - _OBJ_BASE_SIZE)
                cut = len(body) < obj_size - _OBJ_BASE_SIZE
                fh.read(obj_size % 4)  # padding, as python-can reads it
                if obj_type != _blf.LOG_CONTAINER:
                    if cut:
                        stream.stop("object cut off", offset=offset)
                        return
                    continue
                if len(body) < _CONTAINER.size:
                    stream.stop("container header cut off", offset=offset)
                    return
                method, _ = _CONTAINER.unpack_from(body)
                payload = body[_CONTAINER.size:]
                if method == _blf.NO_COMPRESSION:
                    data = payload
                elif method == _blf.ZLIB_DEFLATE:
                    try:
                        data = zlib.decompressobj().decompress(payload)
                    except zlib.error as exc:
                        stream.stop(f"container does not inflate: {exc}", offset=offset)
                        return
                else:
                    LOG.warning("%s: container at byte %d: unknown compression %d; skipped",
                                stream.path, offset, method)
                    continue
                try:
                    for msg in self._parse_container(data):
                        stream.frames += 1
                        yield msg
                except _BadBlfObjectError as exc:
                    stream.stop(
                        f"{exc.reason} (byte {exc.position} of the container's data)",
                        offset=offset,
                    )
                    return
                if cut:
                    stream.stop("container cut off (truncated file)", offset=offset)
                    return
            if b"LOBJ" in self._tail:
                stream.stop("last object incomplete", offset=self._container_offset)
            elif size is not None and self.file_size > size:
                stream.stop(f"file cut off: the header promises {self.file_size} bytes",
                            offset=size)
        except Exception as exc:  # anything else python-can raises on a corrupt object
            stream.stop(f"unreadable object: {exc_line(exc)}", offset=self._container_offset)
        finally:
            self.stop()


def read_blf(path: Path, stream: LogStream) -> Iterator[can.Message]:
    fh = path.open("rb")
    try:
        reader = _GuardedBLFReader(fh, stream)
    except Exception as exc:  # struct.error / BLFParseError on a missing or bad header
        fh.close()
        stream.stop(f"not a readable BLF file: {exc_line(exc)}", offset=0)
        return
    yield from reader
