"""An MCAP file (the format at mcap.dev/spec) read record by record, within named bounds, for a
file that may come from anywhere: every length is checked against what is left of the file and
against :data:`MAX_RECORD_BYTES` before anything is read, a chunk's declared uncompressed size
before it is decompressed (and the decompressor's output is cut there), and a file decompresses
to :data:`MAX_FILE_DECOMPRESSED_BYTES` at most. One chunk is in memory at a time.

A file that does not end in a footer (a recorder that stopped mid-file, a copy cut short) is read
front to back up to where it ends: :class:`CutShort` says where. Schemas, attachments, metadata
and indexes are skipped unread. Errors are :class:`McapFormatError` (a ValueError) naming the
record and its byte offset.
"""
from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass

__all__ = ["MAGIC", "MAX_CHANNELS", "MAX_FILE_DECOMPRESSED_BYTES", "MAX_RECORD_BYTES", "MAX_TOPIC_BYTES", "CutShort",
           "McapFile", "McapFormatError", "Message"]

MAGIC = b"\x89MCAP0\r\n"
# One record at most, on disk and decompressed (a chunk, or a message outside chunks): the
# largest message a recording holds (a plan input, at most plan_input.MAX_INPUT_BYTES = 64 MiB)
# plus a chunk's worth of others (the writers close a chunk past 1 MiB), with room to spare.
MAX_RECORD_BYTES = 80 << 20
# What one file may decompress to in all: 16 x the recorder's default file cap (256 MiB). A
# recording's JPEG and PNG payload compresses little; only a decompression bomb needs more. It
# bounds the time a file takes, not memory (one chunk at a time).
MAX_FILE_DECOMPRESSED_BYTES = 4 << 30
# Channels one file defines: a recording has 6 (12 beside a replay's); ids are 16-bit.
MAX_CHANNELS = 1024
# A channel's topic name (/replay/hydra/plan_input is 25 bytes).
MAX_TOPIC_BYTES = 1024

_HEADER, _FOOTER, _CHANNEL, _MESSAGE, _CHUNK, _DATA_END = 0x01, 0x02, 0x04, 0x05, 0x06, 0x0F
_NAMES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message", 0x06: "Chunk",
          0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment", 0x0A: "AttachmentIndex",
          0x0B: "Statistics", 0x0C: "Metadata", 0x0D: "MetadataIndex", 0x0E: "SummaryOffset", 0x0F: "DataEnd"}
_RECORD = struct.Struct("<BQ")  # opcode, length of what follows
_FOOTER_BYTES = _RECORD.size + 20 + len(MAGIC)  # the footer record (summary start, its offset, crc), magic
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start time, end time, uncompressed size, crc, compression length
_COMPRESSIONS = ("", "zstd", "lz4")
_CHANNEL_PREFIX = 8 + MAX_TOPIC_BYTES  # what is read of a Channel record: id, schema id, topic


class McapFormatError(ValueError):
    """A file that is not well-formed MCAP where it was read (the message names the record)."""


class CutShort(McapFormatError):
    """The file ends inside a record: everything before it was read."""


@dataclass(frozen=True)
class Message:
    """One message on a channel asked for."""

    topic: str
    log_time: int
    data: bytes
    index: int  # its number among the file's messages, in file order (0 = the first)


def _record_name(opcode: int) -> str:
    return _NAMES.get(opcode, f"opcode 0x{opcode:02x}")


class McapFile:
    """The open binary file ``f``: its size, whether it ends in a footer (``whole``), the topics of
    its summary, and its messages read front to back (:meth:`messages`)."""

    def __init__(self, f):
        self.f = f
        self.size = os.fstat(f.fileno()).st_size
        f.seek(0)
        magic = f.read(len(MAGIC))
        if magic != MAGIC:
            if magic and MAGIC.startswith(magic):
                raise CutShort(f"the file ends after {len(magic)} bytes, inside the MCAP magic")
            raise McapFormatError("not an MCAP file (no MCAP magic)")
        self.summary_start = self._footer()
        self.whole = self.summary_start is not None
        self.decompressed = 0  # bytes decompressed so far, against MAX_FILE_DECOMPRESSED_BYTES
        self.channels: dict[int, str] = {}

    def _footer(self) -> int | None:
        """Where the summary section starts (0: there is none) when the file ends in a footer and
        the magic; None when it does not (cut short, or its end is damaged)."""
        at = self.size - _FOOTER_BYTES  # where the footer record starts
        if at < 2 * len(MAGIC):
            return None
        self.f.seek(at)
        tail = self.f.read(_FOOTER_BYTES)
        opcode, length = _RECORD.unpack_from(tail)
        if opcode != _FOOTER or length != 20 or tail[-len(MAGIC):] != MAGIC:
            return None
        start = struct.unpack_from("<Q", tail, _RECORD.size)[0]
        return start if start == 0 or len(MAGIC) < start <= at else None

    # --- records in the file ---------------------------------------------------------------------
    def _records(self, start: int, end: int) -> Iterator[tuple[int, int, int, int]]:
        """(number, opcode, offset of its body, its length) of each record from ``start`` to ``end``."""
        pos, n = start, 0
        while pos < end:
            if pos + _RECORD.size > end:
                raise CutShort(f"record {n} at byte {pos}: the file ends inside its header")
            opcode, length = _RECORD.unpack(self._exact(pos, _RECORD.size))
            body = pos + _RECORD.size
            if length > end - body:
                raise CutShort(f"record {n} ({_record_name(opcode)}) at byte {pos}: its {length} bytes run past "
                               f"the end of the file ({end - body} left)")
            yield n, opcode, body, length
            pos, n = body + length, n + 1

    def _exact(self, at: int, n: int) -> bytes:
        """``n`` bytes from ``at`` (within the size read at the start: only a file that shrank since
        reads fewer)."""
        self.f.seek(at)
        data = self.f.read(n)
        if len(data) != n:
            raise CutShort(f"byte {at}: the file ended while it was read")
        return data

    def _read(self, n: int, opcode: int, body: int, length: int) -> bytes:
        if length > MAX_RECORD_BYTES:
            raise McapFormatError(f"record {n} ({_record_name(opcode)}) at byte {body - _RECORD.size}: {length} "
                                  f"bytes exceed the limit of {MAX_RECORD_BYTES} (MAX_RECORD_BYTES)")
        return self._exact(body, length)

    def summary_topics(self) -> set[str] | None:
        """The topics of the channels the summary lists (None: no footer, or no summary)."""
        if not self.summary_start:
            return None
        topics: dict[int, str] = {}
        for n, opcode, body, length in self._records(self.summary_start, self.size - _FOOTER_BYTES):
            if opcode == _CHANNEL:
                self._channel(topics, self._exact(body, min(length, _CHANNEL_PREFIX)),
                              f"summary record {n} (Channel) at byte {body - _RECORD.size}")
        return set(topics.values())

    def messages(self, topics: set[str]) -> Iterator[Message]:
        """The messages on ``topics``, in file order, up to the end of the data section (or of the
        file: :class:`CutShort` when it ends inside a record)."""
        end = (self.summary_start or self.size - _FOOTER_BYTES) if self.whole else self.size
        index = 0
        for n, opcode, body, length in self._records(len(MAGIC), end):
            where = f"record {n} ({_record_name(opcode)}) at byte {body - _RECORD.size}"
            if n == 0 and opcode != _HEADER:
                raise McapFormatError(f"{where}: expected the Header record first")
            if opcode in (_DATA_END, _FOOTER):
                return
            if opcode == _CHANNEL:
                self._channel(self.channels, self._exact(body, min(length, _CHANNEL_PREFIX)), where)
            elif opcode == _MESSAGE:
                if length < _MESSAGE_HEAD.size:
                    raise McapFormatError(f"{where}: {length} bytes, shorter than a message's header")
                channel, _, log_time, _ = _MESSAGE_HEAD.unpack(self._exact(body, _MESSAGE_HEAD.size))
                topic = self._topic(channel, where)
                if topic in topics:
                    data = self._read(n, opcode, body, length)[_MESSAGE_HEAD.size:]
                    yield Message(topic, log_time, data, index)
                index += 1
            elif opcode == _CHUNK:
                records = self._chunk(self._read(n, opcode, body, length), where)
                index = yield from self._chunk_messages(records, topics, where, index)

    # --- what records hold -----------------------------------------------------------------------
    def _topic(self, channel: int, where: str) -> str:
        topic = self.channels.get(channel)
        if topic is None:
            raise McapFormatError(f"{where}: a message on channel {channel}, which no Channel record defined before it")
        return topic

    @staticmethod
    def _channel(channels: dict[int, str], body, where: str) -> None:
        """Adds the Channel record ``body`` (id, schema id, topic, ...; its first
        ``_CHANNEL_PREFIX`` bytes at least) to ``channels``."""
        if len(body) < 8:
            raise McapFormatError(f"{where}: {len(body)} bytes, shorter than a channel's header")
        channel, _, n = struct.unpack_from("<HHI", body)
        if n > MAX_TOPIC_BYTES:
            raise McapFormatError(f"{where}: a topic of {n} bytes exceeds the limit of {MAX_TOPIC_BYTES} "
                                  f"(MAX_TOPIC_BYTES)")
        if 8 + n > len(body):
            raise McapFormatError(f"{where}: the topic runs past the record's end")
        try:
            topic = bytes(body[8:8 + n]).decode("utf-8")
        except UnicodeDecodeError:
            raise McapFormatError(f"{where}: the topic is not UTF-8") from None
        if channels.get(channel, topic) != topic:
            raise McapFormatError(f"{where}: channel {channel} defined again as {topic[:64]!r}, was "
                                  f"{channels[channel][:64]!r}")
        if channel not in channels and len(channels) >= MAX_CHANNELS:
            raise McapFormatError(f"{where}: more than {MAX_CHANNELS} channels (MAX_CHANNELS)")
        channels[channel] = topic

    def _chunk(self, body: bytes, where: str) -> memoryview:
        """A Chunk record's records, decompressed within the bounds."""
        if len(body) < _CHUNK_HEAD.size:
            raise McapFormatError(f"{where}: {len(body)} bytes, shorter than a chunk's header")
        _, _, size, crc, n = _CHUNK_HEAD.unpack_from(body)
        at = _CHUNK_HEAD.size + n + 8
        if at > len(body):
            raise McapFormatError(f"{where}: the compression name ({n} bytes) runs past the record's end")
        compression = bytes(body[_CHUNK_HEAD.size:at - 8]).decode("ascii", "replace")
        if compression not in _COMPRESSIONS:
            raise McapFormatError(f"{where}: compression {compression[:16]!r}: expected one of none, zstd, lz4")
        (stored,) = struct.unpack_from("<Q", body, at - 8)
        if stored > len(body) - at:
            raise McapFormatError(f"{where}: its {stored} bytes of records run past the record's end")
        if size > MAX_RECORD_BYTES:
            raise McapFormatError(f"{where}: declares {size} bytes uncompressed, over the limit of "
                                  f"{MAX_RECORD_BYTES} (MAX_RECORD_BYTES)")
        if self.decompressed + size > MAX_FILE_DECOMPRESSED_BYTES:
            raise McapFormatError(f"{where}: the file decompresses to more than {MAX_FILE_DECOMPRESSED_BYTES} "
                                  f"bytes (MAX_FILE_DECOMPRESSED_BYTES)")
        self.decompressed += size
        data = _decompress(compression, memoryview(body)[at:at + stored], size, where)
        if crc and zlib.crc32(data) != crc:
            raise McapFormatError(f"{where}: its records do not match the chunk's CRC")
        return memoryview(data)

    def _chunk_messages(self, records: memoryview, topics: set[str], where: str, index: int):
        """The messages on ``topics`` of a chunk's ``records``, numbered among all from ``index``
        (returns the next number); Channel records are added as they come."""
        pos, end = 0, len(records)
        while pos < end:
            at = f"{where}: record at chunk offset {pos}"
            if pos + _RECORD.size > end:
                raise McapFormatError(f"{at}: the chunk ends inside its header")
            opcode, length = _RECORD.unpack_from(records, pos)
            body = pos + _RECORD.size
            if length > end - body:
                raise McapFormatError(f"{at} ({_record_name(opcode)}): its {length} bytes run past the chunk's end")
            if opcode == _CHANNEL:
                self._channel(self.channels, records[body:body + length], at)
            elif opcode == _MESSAGE:
                if length < _MESSAGE_HEAD.size:
                    raise McapFormatError(f"{at}: {length} bytes, shorter than a message's header")
                channel, _, log_time, _ = _MESSAGE_HEAD.unpack_from(records, body)
                topic = self._topic(channel, at)
                if topic in topics:
                    yield Message(topic, log_time, bytes(records[body + _MESSAGE_HEAD.size:body + length]), index)
                index += 1
            pos = body + length
        return index


def _decompress(compression: str, data: memoryview, size: int, where: str) -> bytes:
    """``data`` decompressed: exactly ``size`` bytes, else McapFormatError (the decompressor is
    never asked for more than ``size`` + 1)."""
    if compression == "":
        out = bytes(data)
    elif compression == "zstd":
        import zstandard

        try:
            with zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True) as r:
                out = r.read(size + 1)
        except zstandard.ZstdError as e:
            raise McapFormatError(f"{where}: its zstd data does not decompress ({e})") from None
    else:
        import lz4.frame

        try:
            out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
        except RuntimeError as e:  # lz4's error for corrupt data
            raise McapFormatError(f"{where}: its lz4 data does not decompress ({e})") from None
    if len(out) > size:
        raise McapFormatError(f"{where}: decompresses to more than the {size} bytes it declares")
    if len(out) < size:
        raise McapFormatError(f"{where}: decompresses to {len(out)} bytes, not the {size} it declares")
    return out
