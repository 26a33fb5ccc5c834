"""MCAP files written byte for byte as ``mcap.writer.Writer`` writes them, with a bulk message path.

:class:`McapWriter` is mcap's ``Writer`` with the defaults this project uses (zstd chunks of
``chunk_size`` bytes, every index, summary CRC, no data-section CRC) and one addition,
:meth:`McapWriter.add_messages`: many messages in one call, for well under a microsecond each where
``Writer.add_message`` costs about three (a ``Message`` dataclass, a ``RecordBuilder`` write per field,
statistics and index updates per message): the message headers are packed by one ``struct`` call
each in a ``map``, the records joined once per chunk, the message indexes and statistics worked out
once per chunk (numpy). The file is the same as adding the messages one by one with
``Writer.add_message``: the same chunk boundaries (a chunk is closed right after the message that
takes it over ``chunk_size``), message indexes, statistics and summary (``tests/test_mcap_file.py``).

Chunks can also be built apart from the file (:class:`ChunkBuilder`, e.g. in another process) and
appended whole, in order, with :meth:`McapWriter.add_chunks`: what a job's stream segments are
rendered into (:mod:`modpkm_cnc.planning.stream`).

The cold records (header, schemas, channels, chunks, attachments, metadata, summary) are written by
``mcap.records``; only the message records and message indexes are packed here. Like mcap's writer,
it keeps every chunk index in memory, and the open chunk's records until the chunk is written.
"""

from __future__ import annotations

import struct
import zlib
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import accumulate, repeat
from typing import IO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import LIBRARY_IDENTIFIER, MCAP0_MAGIC

# opcode, record length, channel id, sequence, log time, publish time (then the data)
_MESSAGE = struct.Struct("<BQHIQQ")
_FIELDS = _MESSAGE.size - 9  # record length less the data
# opcode, record length, channel id, entries length (then log time, offset per entry)
_MESSAGE_INDEX = struct.Struct("<BQHI")


def _record(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class _Chunk:
    """The records of the open chunk and what its index and the statistics need of its messages."""

    def __init__(self) -> None:
        self.records: list[bytes] = []
        self.size = 0  # bytes in records
        self.channels: list[int] = []  # of its messages, in order
        self.times: list[int] = []  # log times, ns
        self.offsets: list[int] = []  # of the message records in the chunk

    def add(self, records: list[bytes], size: int) -> None:
        self.records += records
        self.size += size

    def add_messages(self, records: list[bytes], starts: list[int], channels: list[int],
                     times: list[int]) -> None:
        """Message ``records`` (header, data, header, data ...) starting at ``starts`` (from any origin,
        one more for the end of the last) on ``channels`` at log ``times`` (ns)."""
        self.channels += channels
        self.times += times
        self.offsets += map((self.size - starts[0]).__add__, starts[:-1])
        self.add(records, starts[-1] - starts[0])

    def by_channel(self) -> list[tuple[int, np.ndarray]]:
        """(channel id, entries (n, 2) log time, offset) of each channel in order of its first message,
        entries in message order (mcap's message index)."""
        channels = np.array(self.channels)
        ids, first = np.unique(channels, return_index=True)
        entries = np.column_stack([np.array(self.times, dtype=np.uint64),
                                   np.array(self.offsets, dtype=np.uint64)])
        return [(channel, entries[channels == channel]) for channel in ids[np.argsort(first)].tolist()]


@dataclass(frozen=True)
class BuiltChunk:
    """A finished chunk: its ``record`` (opcode included), the log time range of its messages (ns),
    its sizes, and one message index record per channel ``(channel id, record, messages)`` in order of
    each channel's first message. Offsets in the file are given when it is written."""

    record: bytes
    start_time: int
    end_time: int
    compressed_size: int
    uncompressed_size: int
    indexes: tuple[tuple[int, bytes, int], ...]


class ChunkBuilder:
    """Packs records and messages into zstd chunks of ``chunk_size`` bytes as mcap's writer does (a chunk
    is closed right after the record that takes it over ``chunk_size``); the finished chunks wait in
    :meth:`take`. ``level``: zstd level (3 is mcap's)."""

    def __init__(self, chunk_size: int = 1024 * 1024, level: int = 3) -> None:
        self.chunk_size = chunk_size
        self._compress = zstandard.ZstdCompressor(level=level).compress
        self._chunk = _Chunk()
        self._done: list[BuiltChunk] = []

    def add_record(self, record: bytes) -> None:
        """A record that lives in chunks (schema, channel)."""
        self._chunk.add([record], len(record))
        self._close_if_full()

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        """One message (times in ns), as ``Writer.add_message``."""
        header = _MESSAGE.pack(Opcode.MESSAGE, _FIELDS + len(data), channel_id, sequence, log_time,
                               publish_time)
        self._chunk.add_messages([header, data], [0, len(header) + len(data)], [channel_id], [log_time])
        self._close_if_full()

    def add_messages(self, channel_ids: int | Sequence[int], log_times: Sequence[int],
                     datas: Sequence[bytes], sequences: Sequence[int],
                     publish_times: Sequence[int] | None = None) -> None:
        """Messages ``datas`` in this order, as ``add_message`` of each in turn: ``channel_ids`` one id
        for all or one per message, ``log_times`` and ``publish_times`` (the log times when None) in ns,
        as Python ints (``ndarray.tolist()``)."""
        n = len(datas)
        if n == 0:
            return
        channels = [channel_ids] * n if isinstance(channel_ids, int) else list(channel_ids)
        times, seqs = list(log_times), list(sequences)
        publish = times if publish_times is None else list(publish_times)
        if not len(channels) == len(times) == len(seqs) == len(publish) == n:
            raise ValueError("add_messages: channel ids, times, data and sequences differ in length")
        lengths = list(map(_FIELDS.__add__, map(len, datas)))  # of the records after opcode and length
        records: list = [None] * (2 * n)
        records[::2] = map(_MESSAGE.pack, repeat(Opcode.MESSAGE, n), lengths, channels, seqs, times, publish)
        records[1::2] = datas
        starts = list(accumulate(map((9).__add__, lengths), initial=0))  # from the first; then the end
        first = 0
        while first < n:
            chunk = self._chunk
            # mcap closes the chunk right after the first message that takes it over chunk_size
            last = min(bisect_right(starts, self.chunk_size - chunk.size + starts[first], first + 1), n)
            chunk.add_messages(records[2 * first:2 * last], starts[first:last + 1], channels[first:last],
                               times[first:last])
            self._close_if_full()
            first = last

    def _close_if_full(self) -> None:
        if self._chunk.size > self.chunk_size:
            self.close()

    def close(self, *, force: bool = False) -> None:
        """Finish the open chunk if it has messages (or, with ``force``, any record) and open a new one."""
        chunk = self._chunk
        if not chunk.times and not (force and chunk.records):
            return
        start_time, end_time = (min(chunk.times), max(chunk.times)) if chunk.times else (0, 0)
        data = b"".join(chunk.records)
        compressed = self._compress(data)
        record = _record(Chunk(compression="zstd", data=compressed, message_start_time=start_time,
                               message_end_time=end_time, uncompressed_crc=zlib.crc32(data),
                               uncompressed_size=len(data)))
        indexes = []
        for channel, entries in chunk.by_channel() if chunk.times else ():
            length = entries.nbytes
            indexes.append((channel, _MESSAGE_INDEX.pack(Opcode.MESSAGE_INDEX, 6 + length, channel, length)
                            + entries.astype("<u8").tobytes(), len(entries)))
        built = BuiltChunk(record, start_time, end_time, len(compressed), len(data), tuple(indexes))
        self._done.append(built)
        self._chunk = _Chunk()

    def take(self) -> list[BuiltChunk]:
        """The chunks finished since the last call, in order."""
        done, self._done = self._done, []
        return done


def add_messages(writer, channel_ids: int | Sequence[int], log_times: Sequence[int], datas: Sequence[bytes],
                 sequences: Sequence[int], publish_times: Sequence[int] | None = None) -> None:
    """:meth:`McapWriter.add_messages` on ``writer``, or one ``add_message`` each on any other writer
    (mcap's ``Writer``)."""
    if isinstance(writer, McapWriter | ChunkBuilder):
        writer.add_messages(channel_ids, log_times, datas, sequences, publish_times)
        return
    n = len(datas)
    channels = repeat(channel_ids, n) if isinstance(channel_ids, int) else channel_ids
    publish = log_times if publish_times is None else publish_times
    for args in zip(channels, log_times, datas, publish, sequences, strict=True):
        writer.add_message(*args)


class McapWriter:
    """Writes an MCAP file to the binary stream ``output`` as ``mcap.writer.Writer(output,
    chunk_size=chunk_size)`` does (its other options at their defaults), with the methods of it this
    project uses (not ``flush``, and no path or raw stream as ``output``) and a bulk
    :meth:`add_messages`. Offsets in the file are ``output.tell()`` based, as mcap's. ``level``
    is the chunks' zstd level: 3 is mcap's (the same bytes); another level changes only the compressed
    chunk data and the sizes and offsets that follow from it."""

    def __init__(self, output: IO[bytes], *, chunk_size: int = 1024 * 1024, level: int = 3) -> None:
        self._out = output
        self.chunk_size = chunk_size
        # zstd's default level 3 is mcap's; level 1 compresses about twice as fast
        self._builder = ChunkBuilder(chunk_size, level)
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        # statistics of the chunks written (every message is in one): channel id: messages, in order of
        # the first message
        self._message_counts: dict[int, int] = {}
        self._start_time = 0  # ns, over all messages
        self._end_time = 0
        self._chunks = 0

    def start(self, profile: str = "", library: str = LIBRARY_IDENTIFIER) -> None:
        """The magic and the header record."""
        self._out.write(MCAP0_MAGIC)
        self._out.write(_record(Header(profile, library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A new schema (written into the open chunk); returns its id (1, 2, ...)."""
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(schema)
        self._builder.add_record(_record(schema))
        self._write_chunks()
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        """A new channel (written into the open chunk); returns its id (1, 2, ...)."""
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels.append(channel)
        self._builder.add_record(_record(channel))
        self._write_chunks()
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        """One message (times in ns), as ``Writer.add_message``."""
        self._builder.add_message(channel_id, log_time, data, publish_time, sequence)
        self._write_chunks()

    def add_messages(self, channel_ids: int | Sequence[int], log_times: Sequence[int],
                     datas: Sequence[bytes], sequences: Sequence[int],
                     publish_times: Sequence[int] | None = None) -> None:
        """Messages ``datas`` in this order, the file as after ``Writer.add_message`` of each in turn
        (see :meth:`ChunkBuilder.add_messages`)."""
        self._builder.add_messages(channel_ids, log_times, datas, sequences, publish_times)
        self._write_chunks()

    def add_chunks(self, chunks: Sequence[BuiltChunk]) -> None:
        """Chunks built elsewhere (on the channels registered here), after the open chunk, which is
        closed first whatever it holds (its schemas and channels must come before their messages)."""
        self._builder.close(force=True)
        self._write_chunks()
        for chunk in chunks:
            self._write_chunk(chunk)

    def _write_chunks(self) -> None:
        for chunk in self._builder.take():
            self._write_chunk(chunk)

    def _write_chunk(self, chunk: BuiltChunk) -> None:
        """The chunk record and its message indexes, at the end of the file; its index and statistics."""
        self._chunks += 1
        if chunk.indexes:
            self._count(chunk.start_time, chunk.end_time)
        start = self._out.tell()
        written = self._write(chunk.record)
        offset = self._out.tell()
        offsets = {}
        for channel, record, messages in chunk.indexes:
            offsets[channel] = offset
            offset += len(record)
            self._message_counts[channel] = self._message_counts.get(channel, 0) + messages
        length = self._write(b"".join(record for _, record, _ in chunk.indexes))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=chunk.start_time, message_end_time=chunk.end_time, chunk_start_offset=start,
            chunk_length=written, message_index_offsets=offsets, message_index_length=length,
            compression="zstd", compressed_size=chunk.compressed_size,
            uncompressed_size=chunk.uncompressed_size))

    def _count(self, start_time: int, end_time: int) -> None:
        """The file's time range with a chunk of messages from ``start_time`` to ``end_time`` (ns)."""
        self._start_time = start_time if not self._message_counts else min(self._start_time, start_time)
        self._end_time = max(self._end_time, end_time)

    def _write(self, data: bytes) -> int:
        self._out.write(data)
        return len(data)

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str,
                       data: bytes) -> None:
        """An attachment record (between chunks, the open one stays open), times in ns."""
        record = Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                            data=data)
        offset = self._out.tell()
        length = self._write(_record(record))
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=length, create_time=create_time, log_time=log_time, data_size=len(data),
            name=name, media_type=media_type))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (between chunks, the open one stays open)."""
        offset = self._out.tell()
        length = self._write(_record(Metadata(name=name, metadata=data)))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def finish(self) -> None:
        """The last chunk, the summary and the footer (the stream is left open)."""
        self._builder.close()
        self._write_chunks()
        self._out.write(_record(DataEnd(0)))
        summary_start = self._out.tell()
        statistics = Statistics(
            attachment_count=len(self._attachment_indexes), channel_count=len(self._channels),
            channel_message_counts=self._message_counts, chunk_count=self._chunks,
            message_count=sum(self._message_counts.values()), metadata_count=len(self._metadata_indexes),
            message_start_time=self._start_time, message_end_time=self._end_time,
            schema_count=len(self._schemas))
        groups = ((Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
                  (Opcode.STATISTICS, [statistics]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                  (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
                  (Opcode.METADATA_INDEX, self._metadata_indexes))
        summary: list[bytes] = []
        offsets: list[SummaryOffset] = []
        position = summary_start
        for opcode, records in groups:
            group = b"".join(_record(r) for r in records)
            summary.append(group)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=position, group_length=len(group)))
            position += len(group)
        summary += (_record(o) for o in offsets)
        data = b"".join(summary)
        footer = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, position)
        self._out.write(data)
        self._out.write(_record(Footer(summary_start=summary_start, summary_offset_start=position,
                                       summary_crc=zlib.crc32(footer, zlib.crc32(data)))))
        self._out.write(MCAP0_MAGIC)
