"""An MCAP writer for a control loop: cheap per message, compression and disk off the loop's thread.

``mcap.writer.Writer`` builds every record through a Python byte-stream object: about 20 us per
message, half the controller's CPU at 1,000 robots (30,000 messages a second). This writer is
written from the file format (https://mcap.dev/spec) for the one way this project writes:

* a message is one ``struct.pack`` of its record header into the open chunk's ``bytearray`` and
  three appends to C arrays for its index entry (channel, log time, offset);
* a full chunk (``chunk_size`` bytes, or :meth:`McapWriter.flush`) is handed, as bytes, to one
  background thread that compresses it (zstd or lz4; the compressors release the GIL), writes
  the chunk record and its message indexes, and keeps the chunk index for the summary (as
  packed bytes: a few kilobytes per chunk, not Python objects);
* everything the file gets goes through that thread in order, so records land in call order.

:attr:`McapWriter.backlog_bytes` is what is not on disk yet (the open chunk and the chunks
queued behind the thread; :attr:`McapWriter.backlog_max_bytes` its largest value so far). Past
``max_backlog_bytes`` (a disk that cannot keep up) and after a write error (a full disk, EIO, a
file size limit, a closed file) the next call raises :class:`LogWriteError` on the caller's
thread (:meth:`McapWriter.check` asks without writing), so the loop learns of it at once;
:meth:`McapWriter.finish` writes the summary section (schemas, channels, statistics, chunk,
attachment and metadata indexes, summary offsets) and the footer. Files read back with the mcap
library's readers and with :mod:`fleet.log.mcapscan`.

**After a write error** the file is finished as far as the disk allows, never with a gap: the
partly written record is cut off again (``stream.truncate``, when the stream has it), no data
chunk is written after the failed one, and what does not depend on the lost data -- attachments
given with ``salvage=True`` and, at :meth:`McapWriter.finish`, the summary section and footer
describing exactly the chunks on disk -- is still tried, each cut off again if it does not fit;
when the footer does not fit behind such attachments, they are cut off and the footer is tried
alone (an indexed, finished file before an attachment).
:attr:`McapWriter.messages_on_disk` and :meth:`McapWriter.disk_counts` say what the file holds.
"""

from __future__ import annotations

import errno
import queue
import struct
import threading
import zlib
from array import array
from collections.abc import Mapping
from typing import Any, BinaryIO

import numpy as np

__all__ = ["McapWriter", "LogWriteError", "MAGIC", "COMPRESSIONS"]

MAGIC = b"\x89MCAP0\r\n"
COMPRESSIONS = ("zstd", "lz4", "none")
#: zstd's level for chunks: on a megabyte of a 100-robot run log's msgpack messages level 1 took
#: 4.3 ms against 10.0 at the library's default 3, for 0.8 % more bytes (on the view's JSON, 2.3
#: against 4.1 ms, and smaller); the recorder compresses on its thread beside the control loop.
ZSTD_LEVEL = 1

_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _MESSAGE_INDEX, _CHUNK_INDEX = range(1, 9)
_ATTACHMENT, _ATTACHMENT_INDEX, _STATISTICS, _METADATA, _METADATA_INDEX, _SUMMARY_OFFSET, _DATA_END = range(9, 16)

_RECORD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log time, publish time
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


class LogWriteError(OSError):
    """The log cannot be written (the disk, or a backlog the disk does not keep up with).

    ``errno`` is the operating system's error (``ENOSPC``, ``EIO``, ``EFBIG``, ``EBADF``...), 0
    when there is none (a backlog); :attr:`code` is its name."""

    @property
    def code(self) -> str:
        """The error's symbolic name (``ENOSPC``...), ``backlog`` without an errno."""
        return errno.errorcode.get(self.errno or 0, "backlog" if not self.errno else str(self.errno))

    @property
    def reason(self) -> str:
        """The error in words, without the errno prefix (``No space left on device``)."""
        return str(self.strerror if self.strerror is not None else (self.args[0] if self.args else self))


def _string(s: str) -> bytes:
    b = s.encode("utf-8")
    return _U32.pack(len(b)) + b


def _string_map(m: Mapping[str, str]) -> bytes:
    body = b"".join(_string(k) + _string(v) for k, v in m.items())
    return _U32.pack(len(body)) + body


def _record(opcode: int, body: bytes) -> bytes:
    return _RECORD.pack(opcode, len(body)) + body


#: a MessageIndex record's head (opcode, record length, channel id, entries' length) and a chunk
#: index's message index offset (channel id, file offset), packed as the file holds them
_INDEX_HEAD = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("entries", "<u4")])
_INDEX_OFFSET = np.dtype([("channel", "<u2"), ("offset", "<u8")])
_ENTRY = 16  # a MessageIndex entry: log time, offset (u64 each)


def _message_indexes(chunk: _Chunk, base: int) -> tuple[bytes, bytes, np.ndarray, np.ndarray]:
    """The MessageIndex records of ``chunk`` (one per channel, by channel id, each channel's
    messages in file order) when they start at file offset ``base``; the chunk index's offsets
    of them; the channel ids and their message counts.

    Built as arrays: a 1,000-robot chunk holds about 3,000 channels, and a record of each packed
    in Python was most of the writer thread's time holding the GIL (10 chunks a second)."""
    ch = np.frombuffer(chunk.channels, np.uint16)
    if not ch.size:
        return b"", b"", ch, ch
    order = np.argsort(ch, kind="stable")
    ids, first, counts = np.unique(ch[order], return_index=True, return_counts=True)
    heads = np.empty(ids.size, _INDEX_HEAD)
    heads["opcode"] = _MESSAGE_INDEX
    heads["length"] = 6 + _ENTRY * counts
    heads["channel"] = ids
    heads["entries"] = _ENTRY * counts
    entries = np.empty((order.size, 2), "<u8")
    entries[:, 0] = np.frombuffer(chunk.times, np.uint64)[order]
    entries[:, 1] = np.frombuffer(chunk.offsets, np.uint64)[order]
    # record k starts after k heads and the entries of the channels before it
    starts = _INDEX_HEAD.itemsize * np.arange(ids.size) + _ENTRY * first
    out = np.empty(_INDEX_HEAD.itemsize * ids.size + _ENTRY * order.size, np.uint8)
    is_head = np.zeros(out.size, bool)
    is_head[(starts[:, None] + np.arange(_INDEX_HEAD.itemsize)).reshape(-1)] = True
    out[is_head] = heads.view(np.uint8)
    out[~is_head] = entries.view(np.uint8).reshape(-1)
    offsets = np.empty(ids.size, _INDEX_OFFSET)
    offsets["channel"] = ids
    offsets["offset"] = base + starts
    return out.tobytes(), offsets.tobytes(), ids, counts


def _nonzero(counts: np.ndarray) -> dict[int, int]:
    """``{channel id: count}`` of the non-zero counts, by channel id."""
    ids = np.flatnonzero(counts)
    return dict(zip(ids.tolist(), counts[ids].tolist()))


class _Chunk:
    """The open chunk: records, and each message's (channel, log time, offset) for its index."""

    __slots__ = ("buf", "channels", "times", "offsets", "start", "end")

    def __init__(self) -> None:
        self.buf = bytearray()
        self.channels = array("H")
        self.times = array("Q")
        self.offsets = array("Q")
        self.start = -1
        self.end = 0


class McapWriter:
    """Write an MCAP file to ``stream`` (anything with ``write``); see the module docstring.

    Parameters
    ----------
    stream : binary file
        Written from the background thread only, from :meth:`start` on. With ``truncate(size)``
        (and ``seek(pos)``, when truncating does not move the position), a record that fails
        half-way is cut off again, so the file ends on a whole record.
    chunk_size : int
        Uncompressed bytes after which a chunk is closed [B].
    compression : {"zstd", "lz4", "none"}
    max_backlog_bytes : int
        Bytes not yet written (open chunk + queued chunks) beyond which calls raise.
    """

    def __init__(self, stream: BinaryIO, chunk_size: int = 1 << 20, compression: str = "zstd",
                 max_backlog_bytes: int = 256 << 20) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS} (got {compression!r})")
        self.stream = stream
        self.chunk_size = int(chunk_size)
        self.compression = "" if compression == "none" else compression
        self._zstd = None  # the compressor, made at the first chunk
        self.max_backlog_bytes = int(max_backlog_bytes)
        self._chunk = _Chunk()
        self._schemas: list[bytes] = []  # records, for the summary
        self._channels: list[bytes] = []
        self._messages = 0
        self._backlog_max = 0
        # the background thread's state: what is on disk (the summary section describes exactly that)
        self._queue: queue.Queue = queue.Queue()
        self._queued_bytes = 0
        self._lock = threading.Lock()
        self._error: BaseException | None = None
        self._position = 0  # bytes the stream took
        self._durable = 0  # the end of the last whole record group on disk
        self._salvageable = True  # the file ends at _durable: more records may follow
        self._disk_counts = np.zeros(64, np.int64)  # messages on disk, indexed by channel id
        self._disk_messages = 0
        self._disk_chunks = 0
        self._disk_t_start = -1
        self._disk_t_end = 0
        self._disk_attachments: list[str] = []
        self._disk_metadata = 0
        self._footer_written = False
        #: where the file stood before the first attachment written after an error (position,
        #: attachment index bytes, attachments): the footer goes before it if need be
        self._salvage_mark: tuple[int, int, int] | None = None
        self._chunk_indexes = bytearray()
        self._attachment_indexes = bytearray()
        self._metadata_indexes = bytearray()
        self._thread: threading.Thread | None = None
        self._finished = False

    # ------------------------------------------------------------------ the caller's side

    @property
    def backlog_bytes(self) -> int:
        """Bytes handed to the writer and not yet on disk."""
        return len(self._chunk.buf) + self._queued_bytes

    @property
    def backlog_max_bytes(self) -> int:
        """The largest :attr:`backlog_bytes` so far, measured each time a chunk is handed over [B]."""
        return self._backlog_max

    @property
    def messages(self) -> int:
        """Messages handed to the writer."""
        return self._messages

    @property
    def messages_on_disk(self) -> int:
        """Messages in chunks written whole (all of :attr:`messages` once finished without error)."""
        return self._disk_messages

    def disk_counts(self) -> dict[int, int]:
        """Messages on disk per channel id."""
        with self._lock:
            return _nonzero(self._disk_counts)

    @property
    def attachments_on_disk(self) -> tuple[str, ...]:
        """Names of the attachments written whole."""
        return tuple(self._disk_attachments)

    @property
    def footer_written(self) -> bool:
        """The summary section and footer are on disk (the file is a finished MCAP)."""
        return self._footer_written

    @property
    def failed(self) -> bool:
        """A write failed (the file ends at the last whole record before it)."""
        return self._error is not None

    @property
    def error(self) -> LogWriteError | None:
        """The first write error, as :class:`LogWriteError` (None while all is well)."""
        error = self._error
        if error is None or isinstance(error, LogWriteError):
            return error
        code = getattr(error, "errno", None) or 0
        text = getattr(error, "strerror", None) or str(error) or type(error).__name__
        if not code and isinstance(error, ValueError) and "closed file" in text:
            code = errno.EBADF  # io's way of saying the file is closed
        return LogWriteError(code, text) if code else LogWriteError(f"cannot write the log: {text}")

    def start(self, profile: str = "", library: str = "") -> None:
        self._thread = threading.Thread(target=self._work, name="mcap-writer", daemon=True)
        self._thread.start()
        self._submit("raw", MAGIC + _record(_HEADER, _string(profile) + _string(library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = len(self._schemas) + 1
        rec = _record(_SCHEMA, _U16.pack(schema_id) + _string(name) + _string(encoding) + _U32.pack(len(data)) + data)
        self._schemas.append(rec)
        self._chunk.buf += rec  # in the chunk, before any message of it
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: Mapping[str, str] | None = None) -> int:
        channel_id = len(self._channels) + 1
        if channel_id > 0xFFFF:
            raise ValueError("an MCAP file holds at most 65,535 channels")
        rec = _record(_CHANNEL, struct.pack("<HH", channel_id, schema_id) + _string(topic)
                      + _string(message_encoding) + _string_map(metadata or {}))
        self._channels.append(rec)
        self._chunk.buf += rec
        return channel_id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        """One message (times in nanoseconds)."""
        self.add_messages([(channel_id, log_time, data, publish_time, sequence)])

    def add_messages(self, messages: list[tuple[int, int, bytes, int, int]]) -> None:
        """:meth:`add_message` of each ``(channel_id, log_time, data, publish_time, sequence)``, in
        order (one call for a tick's commands or a slice of samples: a thousand of them cost 2 ms
        one call each)."""
        pack, head = _MESSAGE_HEAD.pack, _MESSAGE
        limit = self.chunk_size
        chunk = self._chunk
        buf, channels, times, offsets = chunk.buf, chunk.channels, chunk.times, chunk.offsets
        for channel_id, log_time, data, publish_time, sequence in messages:
            channels.append(channel_id)
            times.append(log_time)
            offsets.append(len(buf))
            buf += pack(head, 22 + len(data), channel_id, sequence & 0xFFFFFFFF, log_time, publish_time)
            buf += data
            if chunk.start < 0 or log_time < chunk.start:
                chunk.start = log_time
            if log_time > chunk.end:
                chunk.end = log_time
            self._messages += 1
            if len(buf) >= limit:
                self.flush()
                chunk = self._chunk
                buf, channels, times, offsets = chunk.buf, chunk.channels, chunk.times, chunk.offsets

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes,
                       salvage: bool = False) -> None:
        """An attachment, after the messages so far. ``salvage``: also after a write error, if
        the file can still take it (no error raised; :attr:`attachments_on_disk` tells)."""
        self._hand_over(check=not salvage)
        body = (struct.pack("<QQ", log_time, create_time) + _string(name) + _string(media_type)
                + _U64.pack(len(data)) + data)
        body += _U32.pack(zlib.crc32(body))
        self._submit("attachment", (_record(_ATTACHMENT, body), log_time, create_time, len(data), name, media_type),
                     check=not salvage)

    def add_metadata(self, name: str, metadata: Mapping[str, str]) -> None:
        self.flush()
        self._submit("metadata", (_record(_METADATA, _string(name) + _string_map(metadata)), name))

    def check(self) -> None:
        """Raise :class:`LogWriteError` if a write has failed (nothing is written)."""
        if self._error is not None:
            raise self.error

    def flush(self) -> None:
        """Close the open chunk (if it holds anything) and queue it for the disk."""
        self._hand_over(check=True)

    def _hand_over(self, check: bool) -> None:
        chunk = self._chunk
        if not chunk.buf:
            if check:
                self.check()
            return
        self._chunk = _Chunk()
        self._submit("chunk", chunk, check=check)

    def wait(self) -> None:
        """Block until everything handed over is on disk (raises what the thread met)."""
        if self._thread is not None:
            self._queue.join()
        self.check()

    def finish(self) -> None:
        """Write the open chunk, the summary section and the footer; idempotent. Raises
        :class:`LogWriteError` if some write failed (what came before stays readable, and the
        summary section and footer are still written when the disk takes them)."""
        if self._finished:
            self.check()
            return
        self._finished = True
        try:
            self._hand_over(check=False)
        finally:
            self._submit("finish", None, check=False)
            self._queue.put(None)
            if self._thread is not None:
                self._thread.join()
        self.check()

    def _submit(self, kind: str, item: Any, check: bool = True) -> None:
        if check:
            self.check()
        size = len(item.buf) if kind == "chunk" else 0
        with self._lock:
            self._queued_bytes += size
        self._queue.put((kind, item, size))
        backlog = self.backlog_bytes
        if backlog > self._backlog_max:
            self._backlog_max = backlog
        if check and backlog > self.max_backlog_bytes:
            raise LogWriteError(f"the log is {backlog / 1e6:.0f} MB behind (the disk does not keep up)")

    # ------------------------------------------------------------------ the writer thread

    def _work(self) -> None:
        q = self._queue
        while True:
            job = q.get()
            if job is None:
                q.task_done()
                return
            kind, item, size = job
            try:
                if self._error is None or (kind != "chunk" and kind != "raw" and self._salvageable):
                    if self._error is not None and kind == "attachment" and self._salvage_mark is None:
                        self._salvage_mark = (self._durable, len(self._attachment_indexes),
                                              len(self._disk_attachments))
                    self._job(kind, item)  # after an error: no data (a gap), only what describes the disk
                    self._durable = self._position
            except BaseException as exc:
                if self._error is None:
                    self._error = exc
                self._cut_back()
            finally:
                with self._lock:
                    self._queued_bytes -= size
                q.task_done()

    def _job(self, kind: str, item: Any) -> None:
        if kind == "raw":
            self._write(item)
        elif kind == "chunk":
            self._write_chunk(item)
        elif kind == "attachment":
            self._write_attachment(*item)
        elif kind == "metadata":
            self._write_metadata(*item)
        elif kind == "finish":
            self._finish()

    def _finish(self) -> None:
        """The summary section and footer; after an error, without the attachments written since
        if they leave no room for it."""
        try:
            self._write_summary()
        except BaseException:
            mark = self._salvage_mark
            if mark is None:
                raise
            self._salvage_mark = None
            self._durable = mark[0]
            self._cut_back()
            if not self._salvageable:
                raise
            del self._attachment_indexes[mark[1]:]
            del self._disk_attachments[mark[2]:]
            self._write_summary()

    def _cut_back(self) -> None:
        """After a failed write: cut the file back to its last whole record (so it stays readable
        to its end and may take more), or, when it cannot be, write nothing more."""
        if self._position == self._durable:
            return
        truncate = getattr(self.stream, "truncate", None)
        if truncate is None:
            self._salvageable = False
            return
        try:
            truncate(self._durable)
            seek = getattr(self.stream, "seek", None)
            if seek is not None:
                seek(self._durable)
            self._position = self._durable
        except (OSError, ValueError):
            self._salvageable = False

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = self.stream.write(view)
            if n is None:
                n = len(view)
            self._position += n  # what the stream took, also of a write that fails later
            view = view[n:]

    def _compress(self, data: bytes) -> bytes:
        if self.compression == "zstd":
            if self._zstd is None:
                import zstandard

                self._zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
            return self._zstd.compress(data)
        if self.compression == "lz4":
            import lz4.frame

            return lz4.frame.compress(data)
        return data

    def _write_chunk(self, chunk: _Chunk) -> None:
        data = bytes(chunk.buf)
        packed = self._compress(data)
        start, end = max(chunk.start, 0), chunk.end
        body = (struct.pack("<QQQI", start, end, len(data), zlib.crc32(data)) + _string(self.compression)
                + _U64.pack(len(packed)) + packed)
        chunk_record = _record(_CHUNK, body)
        chunk_offset = self._position
        # message indexes: one record per channel of the chunk, (log time, offset) in file order
        indexes, offsets, ids, counts = _message_indexes(chunk, chunk_offset + len(chunk_record))
        self._write(chunk_record + indexes)
        self._chunk_indexes += _record(_CHUNK_INDEX, (
            struct.pack("<QQQQ", start, end, chunk_offset, len(chunk_record)) + _U32.pack(len(offsets)) + offsets
            + _U64.pack(len(indexes)) + _string(self.compression) + struct.pack("<QQ", len(packed), len(data))))
        with self._lock:  # on disk now: what the summary section and the callers count
            if ids.size:
                if int(ids[-1]) >= self._disk_counts.size:
                    grown = np.zeros(max(int(ids[-1]) + 1, 2 * self._disk_counts.size), np.int64)
                    grown[:self._disk_counts.size] = self._disk_counts
                    self._disk_counts = grown
                self._disk_counts[ids] += counts  # ids are distinct
            self._disk_messages += len(chunk.channels)
            self._disk_chunks += 1
            if chunk.start >= 0:
                if self._disk_t_start < 0 or chunk.start < self._disk_t_start:
                    self._disk_t_start = chunk.start
                self._disk_t_end = max(self._disk_t_end, chunk.end)

    def _write_attachment(self, rec: bytes, log_time: int, create_time: int, size: int, name: str,
                          media_type: str) -> None:
        offset = self._position
        self._write(rec)
        self._attachment_indexes += _record(_ATTACHMENT_INDEX, struct.pack("<QQQQQ", offset, len(rec), log_time,
                                                                          create_time, size)
                                            + _string(name) + _string(media_type))
        self._disk_attachments.append(name)

    def _write_metadata(self, rec: bytes, name: str) -> None:
        offset = self._position
        self._write(rec)
        self._metadata_indexes += _record(_METADATA_INDEX, struct.pack("<QQ", offset, len(rec)) + _string(name))
        self._disk_metadata += 1

    def _write_summary(self) -> None:
        """DataEnd, the summary section of what is on disk, and the footer, in one write."""
        data_end = _record(_DATA_END, _U32.pack(0))
        summary_start = self._position + len(data_end)
        counts = b"".join(struct.pack("<HQ", cid, n) for cid, n in _nonzero(self._disk_counts).items())
        statistics = _record(_STATISTICS, struct.pack(
            "<QHIIIIQQ", self._disk_messages, len(self._schemas), len(self._channels), len(self._disk_attachments),
            self._disk_metadata, self._disk_chunks, max(self._disk_t_start, 0), self._disk_t_end)
            + _U32.pack(len(counts)) + counts)
        groups = [(_SCHEMA, b"".join(self._schemas)), (_CHANNEL, b"".join(self._channels)), (_STATISTICS, statistics),
                  (_CHUNK_INDEX, bytes(self._chunk_indexes)), (_ATTACHMENT_INDEX, bytes(self._attachment_indexes)),
                  (_METADATA_INDEX, bytes(self._metadata_indexes))]
        summary = bytearray()
        offsets = bytearray()
        for opcode, data in groups:
            if data:
                offsets += _record(_SUMMARY_OFFSET, struct.pack("<BQQ", opcode, summary_start + len(summary), len(data)))
                summary += data
        offset_start = summary_start + len(summary)
        summary += offsets
        footer_head = _RECORD.pack(_FOOTER, 20) + struct.pack("<QQ", summary_start, offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._write(data_end + bytes(summary) + footer_head + _U32.pack(crc) + MAGIC)
        self._footer_written = True
