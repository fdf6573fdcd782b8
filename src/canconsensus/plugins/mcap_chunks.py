"""Faster chunks for mcap's :class:`~mcap.writer.Writer` and :class:`~mcap.stream_reader.
StreamReader` (mcap 1.x): a chunk builder for writing, a chunk reader and a stream reader
for reading.

Written by hand because mcap writes and reads each record field by field (a struct call
and a buffer read or write per field) and gives no batch API; the bytes written are the
same (``tests/test_mcap_log.py`` compares whole files written with this builder and with
mcap's own), and so are the records read. It plugs into private parts of mcap, so
:mod:`.mcap_log` imports it only where it can (an ImportError leaves mcap's own).
"""

from __future__ import annotations

import itertools
import struct
from io import BytesIO
from typing import Any

from mcap._chunk_builder import ChunkBuilder
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, McapRecord, Message, MessageIndex, Schema
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from mcap.writer import Writer

__all__ = [
    "FastChunkBuilder", "IndexSkippingStreamReader", "MessageAppender", "read_chunk",
    "use_fast_chunks",
]

# mcap's Writer writes a message record field by field (a struct.pack, a buffer write and,
# for its length, a seek back per field) and its message index entry by entry: with two
# records per frame, more than half of the writer process's time. The two classes below
# write the same bytes in one pack each; the Writer is handed the chunk builder (see
# use_fast_chunks) and does everything else (chunks, statistics, summary) as before.
MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # opcode, record length, channel, seq, times
MESSAGE_FIELDS = 2 + 4 + 8 + 8  # the record length before the data
INDEX_HEADER = struct.Struct("<BQHI")  # opcode, record length, channel, entries' bytes


class FastMessageIndex(MessageIndex):
    """A message index record, written with one pack for all its (time, offset) entries."""

    def write(self, stream: RecordBuilder) -> None:
        size = 16 * len(self.records)
        stream.write(INDEX_HEADER.pack(Opcode.MESSAGE_INDEX, 2 + 4 + size, self.channel_id,
                                        size))
        stream.write(struct.pack(f"<{2 * len(self.records)}Q",
                                 *itertools.chain.from_iterable(self.records)))


class FastChunkBuilder(ChunkBuilder):
    """mcap's chunk builder, with each message record written by one pack."""

    def add_message(self, message: Message) -> None:
        self.add_record(message.channel_id, message.log_time, message.data,
                        message.publish_time, message.sequence)

    def add_record(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                   sequence: int) -> int:
        """Add a message record from its fields; returns the chunk's size after it."""
        if self.num_messages == 0 or log_time < self.message_start_time:
            self.message_start_time = log_time
        if log_time > self.message_end_time:  # noqa: PLR1730 (cheaper than max)
            self.message_end_time = log_time
        index = self.message_indices.get(channel_id)
        if index is None:
            index = self.message_indices[channel_id] = FastMessageIndex(
                channel_id=channel_id, records=[])
        buffer = self.record_writer._buffer  # mcap's RecordBuilder writes to it
        index.records.append((log_time, buffer.tell()))
        self.num_messages += 1
        buffer.write(MESSAGE_HEADER.pack(
            Opcode.MESSAGE, MESSAGE_FIELDS + len(data), channel_id, sequence, log_time,
            publish_time))
        buffer.write(data)
        return buffer.tell()


class MessageAppender:
    """``Writer.add_message`` of a chunked Writer that has the fast builder, made lighter.

    mcap's ``add_message`` builds a ``Message`` record object, then updates the statistics
    and the chunk through name-mangled attributes, for each of a frame's two records. This
    does the same updates in the same order, on the Writer's own statistics, builder and
    chunk size, and closes a chunk where ``add_message`` would: after a message that takes
    the chunk past its size; the record itself goes through the builder's
    :meth:`FastChunkBuilder.add_record`. The file is the same, byte for byte (the test that
    compares the fast builder with mcap's covers it).
    """

    def __init__(self, writer: Writer, builder: FastChunkBuilder) -> None:
        self._statistics = writer._Writer__statistics  # type: ignore[attr-defined]
        self._chunk_size: int = writer._Writer__chunk_size  # type: ignore[attr-defined]
        self._finalize_chunk = writer._Writer__finalize_chunk  # type: ignore[attr-defined]
        self._builder = builder

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        statistics = self._statistics
        if statistics.message_count == 0 or log_time < statistics.message_start_time:
            statistics.message_start_time = log_time
        if log_time > statistics.message_end_time:  # noqa: PLR1730 (cheaper than max)
            statistics.message_end_time = log_time
        statistics.channel_message_counts[channel_id] += 1
        statistics.message_count += 1
        if self._builder.add_record(channel_id, log_time, data, publish_time,
                                    sequence) > self._chunk_size:
            self._finalize_chunk()


def use_fast_chunks(writer: Writer) -> MessageAppender | None:
    """Give an mcap Writer that chunks (and has not started a chunk) the fast builder, and
    return the appender that adds messages to it (None: the Writer keeps its own builder).

    The Writer keeps its builder in a private attribute (mcap 1.x): one of another
    layout keeps its own, which writes the same file more slowly.
    """
    attribute = "_Writer__chunk_builder"
    builder = getattr(writer, attribute, None)
    if type(builder) is not ChunkBuilder or builder.num_messages or builder.count:
        return None
    if not all(hasattr(writer, name) for name in (
            "_Writer__statistics", "_Writer__chunk_size", "_Writer__finalize_chunk")):
        return None
    fast = FastChunkBuilder()
    setattr(writer, attribute, fast)
    return MessageAppender(writer, fast)


# -- reading --------------------------------------------------------------------------

RECORD_HEADER = struct.Struct("<BQ")  # opcode, record length
MESSAGE_FIELDS_READ = struct.Struct("<HIQQ")  # channel, sequence, log time, publish time


def read_chunk(chunk: Chunk, validate_crc: bool = False) -> list[McapRecord]:
    """The records in ``chunk``, as mcap's ``breakup_chunk`` gives them: its messages,
    channels and schemas, in order (other records skipped), all of them or an error.

    A message record is read with one unpack; channels and schemas by mcap's own
    readers. A record that runs past the chunk's data raises mcap's ``EndOfFile``, as
    mcap's reader of the chunk's stream does. Each record ends where its length says
    (mcap reads on from where a channel's or schema's fields end: the same in any file
    whose lengths are right).
    """
    stream, size = get_chunk_data_stream(chunk, validate_crc=validate_crc)  # decompressed
    data = stream.read(size) if size else b""
    records: list[McapRecord] = []
    pos = 0
    while pos < size:
        if pos + 9 > size:
            raise EndOfFile()
        opcode, length = RECORD_HEADER.unpack_from(data, pos)
        start = pos + 9
        pos = start + length
        if pos > size:
            raise EndOfFile()
        if opcode == Opcode.MESSAGE:
            if length < MESSAGE_FIELDS:
                raise EndOfFile()
            channel_id, sequence, log_time, publish_time = MESSAGE_FIELDS_READ.unpack_from(
                data, start)
            records.append(Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                                   publish_time=publish_time,
                                   data=data[start + MESSAGE_FIELDS:pos]))
        elif opcode == Opcode.CHANNEL:
            records.append(Channel.read(ReadDataStream(BytesIO(data[start:pos]))))
        elif opcode == Opcode.SCHEMA:
            records.append(Schema.read(ReadDataStream(BytesIO(data[start:pos]))))
    return records


class IndexSkippingStreamReader(StreamReader):
    """mcap's stream reader, giving each message index record without its entries.

    mcap reads a message index entry by entry (two 8-byte reads each): in a log of two
    records a frame, a third of a sequential read. A reader that iterates the file in
    order does not need them; the record's bytes are still read (and checked by the data
    section's CRC), in one read.
    """

    def _read_record(self, opcode: int, length: int) -> Any:
        stream = getattr(self, "_stream", None)  # mcap 1.x's: else mcap's own reading
        if (opcode != Opcode.MESSAGE_INDEX or length < 2  # shorter: mcap's own error
                or not isinstance(stream, ReadDataStream)):
            return super()._read_record(opcode, length)
        channel_id = stream.read2()
        if len(stream.read(length - 2)) < length - 2:  # cut short: as mcap stops, here
            raise EndOfFile()
        return MessageIndex(channel_id=channel_id, records=[])

