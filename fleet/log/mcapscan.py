"""A sequential MCAP reader that keeps up with long logs and tolerates a cut end.

``mcap.stream_reader.StreamReader`` builds a Python object for every record, message indexes
included (one per channel per chunk: 130 k of them in a 100-robot, 100 s log), and reads through a
byte-at-a-time stream: about 300 k records a second. A log reader of this project needs only the
messages in file order, the channels, schemas, attachments and metadata, so this module walks
the records itself, straight from the file format (https://mcap.dev/spec): one ``read`` per
top-level record, each chunk decompressed at once (zstd or lz4, as the writer chose) and its
message records sliced out with ``struct.unpack_from``; index and summary records are skipped by
their length.

Reading stops at the first incomplete or damaged record (a killed writer, a partial copy): what
came before is delivered, and :class:`ScanResult` says where and why.

Records go to a :class:`ScanSink`; :func:`fleet.log.recorder.read_messages` collects them in
memory, :mod:`fleet.log.stream` reduces them as they come.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

__all__ = ["MAGIC", "ScanSink", "ScanResult", "scan_mcap", "McapFormatError"]

MAGIC = b"\x89MCAP0\r\n"

# opcodes (MCAP spec, "Records")
_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _MESSAGE_INDEX, _ATTACHMENT, _METADATA, _DATA_END = (
    0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x09, 0x0C, 0x0F)

_BLOCK = 1 << 20  # bytes read at a time
#: The records :class:`_Walker` reads (indexes, statistics, summary offsets, data end are skipped).
_WALKED = frozenset((_HEADER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _ATTACHMENT, _METADATA))
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_MESSAGE_RECORD_HEAD = struct.Struct("<BQHIQQ")  # both, for a message record
_CHUNK_HEAD = struct.Struct("<QQQI")  # message start, end, uncompressed size, uncompressed crc
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
#: Largest record accepted [bytes] (a garbled length field must not allocate gigabytes).
MAX_RECORD = 1 << 31


class McapFormatError(ValueError):
    """A record that does not parse (a damaged file)."""


class ScanSink(Protocol):
    """Receives the records of a file, in file order (messages inside chunks in chunk order).

    A sink whose class also has ``message_batch(messages)`` receives each run of consecutive
    message records of a chunk at once instead, as a list of ``(channel_id, sequence,
    log_time_ns, publish_time_ns, data)`` tuples (a call per message is a tenth of a 100-robot
    log's reading time); the other records still come one by one, in order between the runs.
    """

    def header(self, profile: str, library: str) -> None: ...
    def schema(self, schema_id: int, name: str, encoding: str, data: bytes) -> None: ...
    def channel(self, channel_id: int, schema_id: int, topic: str, message_encoding: str) -> None: ...
    def message(self, channel_id: int, sequence: int, log_time_ns: int, publish_time_ns: int, data: bytes) -> None: ...
    def attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int) -> None: ...
    def metadata_record(self, name: str, values: dict[str, str]) -> None: ...


@dataclass
class ScanResult:
    """How a scan ended: ``complete`` if the footer was read; otherwise ``error`` says where
    reading stopped (everything before it was delivered)."""

    complete: bool
    error: str | None
    bytes_read: int
    messages: int


def _string(buf, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + n
    if end > len(buf):
        raise McapFormatError("string runs past its record")
    return bytes(buf[pos + 4:end]).decode("utf-8"), end


def _string_map(buf, pos: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + n
    out: dict[str, str] = {}
    while pos < end:
        key, pos = _string(buf, pos)
        value, pos = _string(buf, pos)
        out[key] = value
    return out, end


def _decompress(kind: str, data: bytes, size: int) -> bytes:
    if kind == "":
        return data
    try:
        if kind == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if kind == "lz4":
            import lz4.frame

            return lz4.frame.decompress(data)
    except Exception as exc:
        raise McapFormatError(f"{kind} chunk does not decompress ({type(exc).__name__}: {exc})") from None
    raise McapFormatError(f"unsupported chunk compression {kind!r}")


class _Walker:
    """The record loop over one buffer (the file's top level, or a chunk's records)."""

    def __init__(self, sink: ScanSink) -> None:
        self.sink = sink
        self.messages = 0
        # looked up on the class: a sink's __getattr__ must not turn into a batch method
        batch = getattr(type(sink), "message_batch", None)
        self.batch = self._one_by_one if batch is None else batch.__get__(sink)

    def _one_by_one(self, messages: list[tuple[int, int, int, int, bytes]]) -> None:
        message = self.sink.message
        for m in messages:
            message(*m)

    def records(self, buf: bytes) -> None:
        """Every record of a decompressed chunk (messages, schemas, channels): the runs of
        messages between other records, each delivered before the next record is walked (and
        before a damaged one raises)."""
        batch_sink = self.batch
        head, mhead, both = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from, _MESSAGE_RECORD_HEAD.unpack_from
        pos, end = 0, len(buf)
        whole = end - _MESSAGE_RECORD_HEAD.size  # up to here a message record's head fits in the chunk
        run: list[tuple[int, int, int, int, bytes]] = []
        append = run.append
        try:
            while pos < end:
                if pos <= whole:  # both heads in one unpack (a message record is the common case)
                    op, length, channel_id, sequence, log_time, publish_time = both(buf, pos)
                    nxt = pos + 9 + length
                    if nxt > end:
                        raise McapFormatError("record runs past its chunk")
                    if op == _MESSAGE:
                        append((channel_id, sequence, log_time, publish_time, buf[pos + 31:nxt]))
                        pos = nxt
                        continue
                if pos + 9 > end:
                    raise McapFormatError("record header runs past its chunk")
                op, length = head(buf, pos)
                body = pos + 9
                nxt = body + length
                if nxt > end:
                    raise McapFormatError("record runs past its chunk")
                if op == _MESSAGE:
                    channel_id, sequence, log_time, publish_time = mhead(buf, body)
                    append((channel_id, sequence, log_time, publish_time, buf[body + 22:nxt]))
                else:
                    if run:
                        done, run = run, []
                        append = run.append
                        self.messages += len(done)
                        batch_sink(done)
                    self.record(op, buf, body, nxt)
                pos = nxt
        except (McapFormatError, struct.error):
            if run:  # what came before the damage is delivered, as record by record
                self.messages += len(run)
                batch_sink(run)
            raise
        if run:
            self.messages += len(run)
            batch_sink(run)

    def record(self, op: int, buf, pos: int, end: int) -> None:
        sink = self.sink
        if op == _MESSAGE:
            channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(buf, pos)
            sink.message(channel_id, sequence, log_time, publish_time, bytes(buf[pos + 22:end]))
            self.messages += 1
        elif op == _CHANNEL:
            channel_id, schema_id = struct.unpack_from("<HH", buf, pos)
            topic, p = _string(buf, pos + 4)
            encoding, p = _string(buf, p)
            sink.channel(channel_id, schema_id, topic, encoding)
        elif op == _SCHEMA:
            (schema_id,) = _U16.unpack_from(buf, pos)
            name, p = _string(buf, pos + 2)
            encoding, p = _string(buf, p)
            (n,) = _U32.unpack_from(buf, p)
            sink.schema(schema_id, name, encoding, bytes(buf[p + 4:p + 4 + n]))
        elif op == _CHUNK:
            _start, _end, size, crc = _CHUNK_HEAD.unpack_from(buf, pos)
            kind, p = _string(buf, pos + 28)
            (n,) = _U64.unpack_from(buf, p)
            if p + 8 + n > end:
                raise McapFormatError("chunk data runs past its record")
            data = _decompress(kind, bytes(buf[p + 8:p + 8 + n]), size)
            if len(data) != size or (crc and zlib.crc32(data) != crc):
                raise McapFormatError("chunk fails its CRC or size check")
            self.records(data)
        elif op == _ATTACHMENT:
            log_time, _create = struct.unpack_from("<QQ", buf, pos)
            name, p = _string(buf, pos + 16)
            media_type, p = _string(buf, p)
            (n,) = _U64.unpack_from(buf, p)
            sink.attachment(name, media_type, bytes(buf[p + 8:p + 8 + n]), log_time)
        elif op == _METADATA:
            name, p = _string(buf, pos)
            values, _ = _string_map(buf, p)
            sink.metadata_record(name, values)
        elif op == _HEADER:
            profile, p = _string(buf, pos)
            library, _ = _string(buf, p)
            sink.header(profile, library)
        # message indexes, chunk indexes, statistics, summary offsets, data end: not needed


def _capped_read(f, limit: int) -> Callable[[int], bytes]:
    """``f.read`` that stops after the file's first ``limit`` bytes."""
    left = max(int(limit), 0)

    def read(n: int) -> bytes:
        nonlocal left
        data = f.read(min(n, left))
        left -= len(data)
        return data

    return read


def scan_mcap(path: str | os.PathLike[str], sink: ScanSink,
              progress: Callable[[int], None] | None = None, progress_every: int = 1 << 22,
              limit: int | None = None) -> ScanResult:
    """Walk the records of the MCAP file at ``path`` into ``sink``, as far as the file goes.

    ``progress`` is called with the bytes read so far, about every ``progress_every`` bytes and
    at the end. ``limit``: read no more than the file's first ``limit`` bytes, as if it ended
    there (two scans of a file that is still being written then read the same records).

    Raises
    ------
    OSError
        The file cannot be opened or read.
    """
    walker = _Walker(sink)
    error: str | None = None
    complete = False
    next_progress = progress_every
    with open(path, "rb") as f:
        read = f.read if limit is None else _capped_read(f, limit)
        # read in blocks, the records walked in memory: most top-level records are message indexes
        # (one per channel per chunk), skipped by their length without a read call each. (Not
        # mapped: a writer that cuts its failed chunk off would fault a mapped reader.)
        buf = read(max(_BLOCK, 64))
        if buf[:len(MAGIC)] != MAGIC:
            return ScanResult(False, "not an MCAP file (bad magic)", min(len(buf), len(MAGIC)), 0)
        base, pos = 0, len(MAGIC)  # file offset of buf[0]; the next record's index in buf
        head = _RECORD_HEAD.unpack_from
        while True:
            if pos + 9 > len(buf):
                buf, base, pos = buf[pos:] + read(_BLOCK), base + pos, 0
            offset = base + pos
            if pos >= len(buf):
                error = "no footer"
                break
            if pos + 9 > len(buf):
                error = f"incomplete record header at byte {offset}"
                break
            op, length = head(buf, pos)
            if length > MAX_RECORD:
                error = f"record at byte {offset} claims {length} bytes"
                break
            body, end = pos + 9, pos + 9 + length
            if end + len(MAGIC) > len(buf):  # the record (and a magic after a footer) not all in the block
                buf = buf[pos:] + read(max(_BLOCK, end + len(MAGIC) - len(buf)))
                base, body, end, pos = base + pos, 9, 9 + length, 0
                if end > len(buf):
                    error = f"incomplete record at byte {offset} ({len(buf) - body} of {length} bytes)"
                    break
            if op == _FOOTER:
                complete = True
                offset = base + end
                if buf[end:end + len(MAGIC)] == MAGIC:
                    offset += len(MAGIC)
                break
            if op in _WALKED:  # each record on its own bytes, so nothing reads past its end
                try:
                    walker.record(op, buf[body:end], 0, length)
                except (McapFormatError, struct.error, UnicodeDecodeError) as exc:
                    error = f"damaged record at byte {offset} ({type(exc).__name__}: {exc})"
                    break
            pos = end
            # a chunk's message indexes (one per channel) skipped in a tight loop; anything else,
            # or a record that is not all in the block, goes round the checks above
            size = len(buf) - len(MAGIC)
            while pos + 9 <= size:
                op, length = head(buf, pos)
                if op != _MESSAGE_INDEX or pos + 9 + length > size:
                    break
                pos += 9 + length
            end = pos
            offset = base + end
            if progress is not None and offset >= next_progress:
                progress(offset)
                next_progress = offset + progress_every
    if progress is not None:
        progress(offset)
    return ScanResult(complete, error, offset, walker.messages)
