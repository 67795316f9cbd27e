"""MCAP shell: a crash-tolerant log writer and a reader that accepts truncated files.

Writing
-------
:class:`McapRecorder` wraps :class:`fleet.log.mcapwrite.McapWriter` (a message is a few
microseconds on the caller's thread; compression and the disk are on the writer's own thread)
in a context manager: ``__enter__`` starts the file, writes a ``fleet`` metadata record and
attaches the configuration text; ``__exit__`` always finishes the file (summary, indexes,
footer), also when the block raises.

A process killed with SIGKILL cannot finish its file, so the recorder bounds what such a kill
loses: chunks are cut at ``chunk_size`` (1 MiB before compression by default) and every
``flush_interval_s`` of wall time, and every byte the writer emits goes straight to the
operating system (no user-space buffer), so the file on disk ends at most the writer's backlog
behind (:attr:`McapRecorder.backlog_bytes`: about one chunk). :func:`read_messages` reads such a
file up to its last complete chunk. A write that fails (a full disk, EIO, a file size limit, a
closed file) raises :class:`fleet.log.mcapwrite.LogWriteError` from the next call on the caller's
thread (:meth:`McapRecorder.check` asks without writing); the file is then finished as far as
the disk allows (:mod:`fleet.log.mcapwrite`), and :meth:`McapRecorder.disk_counts` says what it
holds.

Threading: one thread writes. Calls are serialised by a lock, so an occasional write from another
thread is safe, but the recorder is built for one loop that owns it.

Times are seconds (float) in the API and nanoseconds in the file.
"""

from __future__ import annotations

import errno
import json
import os
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import msgpack
import orjson

import fleet
from fleet.errors import RuntimeFault
from fleet.log.layout import (
    CONFIG_ATTACHMENT,
    CONFIG_MEDIA_TYPE,
    ENCODING_JSON,
    ENCODING_MSGPACK,
    METADATA_NAME,
    PROFILE,
    SCHEMA_ENCODING_JSONSCHEMA,
)
from fleet.log.mcapscan import scan_mcap
from fleet.log.mcapwrite import COMPRESSIONS, LogWriteError, McapWriter

#: The library field of the file header.
LIBRARY_IDENTIFIER = "fleet.log.mcapwrite"


def _ns(t_s: float) -> int:
    """Seconds to integer nanoseconds (MCAP stores unsigned 64-bit times)."""
    ns = round(t_s * 1e9)
    if ns < 0:
        raise ValueError(f"MCAP times must be >= 0 s (got {t_s!r})")
    return ns


def _json_default(obj: Any) -> Any:
    """JSON fallback for numpy scalars/arrays, tuples inside dataclasses and the like."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    return str(obj)


_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def encode_json(obj: Any) -> bytes:
    """Compact JSON bytes, as :meth:`McapRecorder.write_json` writes them.

    orjson, not the standard library: a tick's diagnostics record of 1,000 robots (some 30,000
    floats) is 15 ms through ``json.dumps`` and under 1 ms through orjson, on the loop's thread.
    Non-finite floats become ``null`` (records are made JSON-ready before, so none are expected).
    """
    return orjson.dumps(obj, default=_json_default, option=_ORJSON_OPTIONS)


class _DirectFile:
    """A write-only file whose ``write`` goes straight to the OS (``os.write``).

    ``mcap.writer.Writer`` wraps raw files in a ``BufferedWriter``; this class is deliberately
    not an ``io.RawIOBase`` so it is used as is, and what the writer has emitted survives a
    SIGKILL. The writer emits whole chunks, so this costs a few system calls per chunk.
    """

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes) -> int:
        """One ``os.write``: returns how much the OS took (the writer writes the rest, and so
        knows how far a write that fails half-way got)."""
        n = os.write(self._fd, data)
        self._pos += n
        return n

    # (the writer thread's only use of the file)

    def tell(self) -> int:
        return self._pos

    def truncate(self, size: int) -> None:
        """Cut the file to ``size`` bytes and write on from there (after a failed write)."""
        os.ftruncate(self._fd, size)
        os.lseek(self._fd, size, os.SEEK_SET)
        self._pos = size

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    @property
    def closed(self) -> bool:
        return self._fd < 0


class McapRecorder:
    """Write one run to an MCAP file.

    Parameters
    ----------
    path : str or Path
        Output file; parent directories are created.
    profile : str
        MCAP profile written in the header.
    metadata : mapping, optional
        Extra entries of the ``fleet`` metadata record (e.g. ``config_name``, ``mode``, ``law``);
        values are stored as strings (non-strings as JSON). ``software_version`` (``fleet.__version__``)
        and ``start_time`` (ISO 8601, UTC) / ``start_time_unix_s`` are added unless given.
    config_text : str, optional
        The configuration file text, attached as ``config.yaml`` (``application/yaml``).
    chunk_size : int
        Uncompressed bytes after which a chunk is written [B].
    flush_interval_s : float or None
        Wall time after which an open chunk is written even if small [s]; None disables.
    compression : {"zstd", "lz4", "none"}

    Examples
    --------
    >>> with McapRecorder("run.mcap", metadata={"config_name": "lab"}, config_text=text) as rec:
    ...     rec.channel("fleet/lab/robot/1/state", "fleet.State", STATE_SCHEMA)
    ...     rec.write("fleet/lab/robot/1/state", payload, log_time_s=t, publish_time_s=stamp)
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        profile: str = PROFILE,
        metadata: Mapping[str, Any] | None = None,
        config_text: str | None = None,
        *,
        chunk_size: int = 1 << 20,
        flush_interval_s: float | None = 1.0,
        compression: str = "zstd",
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {sorted(COMPRESSIONS)} (got {compression!r})")
        self.path = Path(path)
        self.profile = profile
        self.metadata = dict(metadata or {})
        self.config_text = config_text
        self.chunk_size = int(chunk_size)
        self.flush_interval_s = flush_interval_s
        self.compression = compression
        self._channels: dict[str, int] = {}
        self._sequence: list[int] = [0]  # messages written per channel id (the next message's sequence)
        self._schemas: dict[tuple[str, str], int] = {}
        self._lock = threading.Lock()
        self._file: _DirectFile | None = None
        self._writer: McapWriter | None = None
        self._last_flush = 0.0
        self._finished = False

    # ------------------------------------------------------------------ lifecycle

    def __enter__(self) -> McapRecorder:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        """Create the file, write the header, the metadata record and the config attachment.

        Raises
        ------
        RuntimeFault
            The file cannot be created, or its first records cannot be written (exit 3 for the
            commands).
        """
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = _DirectFile(self.path)
        except OSError as exc:
            raise RuntimeFault(f"cannot write log {self.path}: {exc.strerror or exc}") from None
        self._writer = McapWriter(self._file, chunk_size=self.chunk_size, compression=self.compression)
        self._writer.start(self.profile, library=f"fleet-lab/{fleet.__version__} {LIBRARY_IDENTIFIER}")
        now = time.time()
        meta = {
            "software_version": fleet.__version__,
            "start_time": datetime.fromtimestamp(now, UTC).isoformat(),
            "start_time_unix_s": repr(now),
        }
        meta.update(self.metadata)
        self._writer.add_metadata(METADATA_NAME, {str(k): v if isinstance(v, str) else
                                                  json.dumps(v, default=_json_default)
                                                  for k, v in meta.items()})
        if self.config_text is not None:
            ns = _ns(now)
            self._writer.add_attachment(create_time=ns, log_time=ns, name=CONFIG_ATTACHMENT,
                                        media_type=CONFIG_MEDIA_TYPE, data=self.config_text.encode())
        try:  # the first records on disk before anything else happens (a full disk is known now)
            self._writer.wait()
        except LogWriteError as exc:
            self._finished = True
            try:
                self._writer.finish()
            except LogWriteError:
                pass
            self._file.close()
            raise RuntimeFault(f"cannot write log {self.path}: {exc.reason}") from None
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Finish the file (summary, indexes, footer) and close it; idempotent.

        Raises
        ------
        LogWriteError
            Some write failed (now or earlier; the file is finished as far as the disk allowed:
            :attr:`footer_written`, :meth:`disk_counts`). Raised once.
        """
        with self._lock:
            if self._finished or self._file is None:
                return
            self._finished = True
            try:
                self._writer.finish()
                self._file.fsync()
            except LogWriteError:
                raise
            except OSError as exc:  # fsync: EIO
                raise LogWriteError(exc.errno or 0, exc.strerror or str(exc)) from None
            finally:
                self._file.close()

    @property
    def closed(self) -> bool:
        return self._finished

    def check(self) -> None:
        """Raise :class:`LogWriteError` if a write has failed (cheap: nothing is written)."""
        writer = self._writer
        if writer is not None:
            writer.check()

    @property
    def failed(self) -> bool:
        """A write failed (:attr:`error`)."""
        return self._writer is not None and self._writer.failed

    @property
    def error(self) -> LogWriteError | None:
        return None if self._writer is None else self._writer.error

    @property
    def backlog_max_bytes(self) -> int:
        """The writer's largest backlog so far [B] (:attr:`McapWriter.backlog_max_bytes`)."""
        return 0 if self._writer is None else self._writer.backlog_max_bytes

    @property
    def messages(self) -> int:
        """Messages handed to the writer."""
        return 0 if self._writer is None else self._writer.messages

    @property
    def messages_on_disk(self) -> int:
        """Messages in chunks written whole."""
        return 0 if self._writer is None else self._writer.messages_on_disk

    def disk_counts(self) -> Counter[str]:
        """Messages on disk per topic (what the file holds, whatever failed after)."""
        if self._writer is None:
            return Counter()
        by_id = self._writer.disk_counts()
        return Counter({topic: by_id[cid] for topic, cid in self._channels.items() if by_id.get(cid)})

    @property
    def footer_written(self) -> bool:
        """The file is a finished MCAP (summary section and footer on disk)."""
        return self._writer is not None and self._writer.footer_written

    @property
    def attachments_on_disk(self) -> tuple[str, ...]:
        return () if self._writer is None else self._writer.attachments_on_disk

    @property
    def counts(self) -> Counter[str]:
        """Messages written per topic."""
        return Counter({topic: self._sequence[cid] for topic, cid in self._channels.items() if self._sequence[cid]})

    @property
    def backlog_bytes(self) -> int:
        """Bytes handed to the writer and not on disk yet (0 once closed)."""
        writer = self._writer
        return 0 if writer is None or self._finished else writer.backlog_bytes

    def _require_open(self) -> McapWriter:
        if self._writer is None or self._finished:
            raise LogWriteError(errno.EBADF, f"the log {self.path} is closed")
        return self._writer

    # ------------------------------------------------------------------ records

    def channel(
        self,
        topic: str,
        schema_name: str,
        json_schema: Mapping[str, Any] | None,
        message_encoding: str = ENCODING_MSGPACK,
    ) -> int:
        """Register ``topic`` once and return its channel id (later calls return the cached id).

        ``json_schema`` is stored as a ``jsonschema`` schema named ``schema_name``; None registers
        the channel without a schema.
        """
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        with self._lock:
            writer = self._require_open()
            schema_id = 0
            if json_schema is not None:
                data = json.dumps(json_schema, sort_keys=True).encode()
                key = (schema_name, data.decode())
                schema_id = self._schemas.get(key, 0)
                if not schema_id:
                    schema_id = writer.register_schema(schema_name, SCHEMA_ENCODING_JSONSCHEMA, data)
                    self._schemas[key] = schema_id
            cid = writer.register_channel(topic, message_encoding, schema_id)
            self._channels[topic] = cid
            self._sequence.append(0)
            return cid

    def write(self, topic: str, payload: bytes, log_time_s: float, publish_time_s: float | None = None) -> None:
        """Append one message to a registered topic.

        Parameters
        ----------
        topic : str
            A topic registered with :meth:`channel`.
        payload : bytes
            The encoded message (as sent on the wire for Zenoh channels).
        log_time_s : float
            When the message was received/recorded [s].
        publish_time_s : float, optional
            When it was sent (the sender's stamp) [s]; defaults to ``log_time_s``.
        """
        cid = self._channels.get(topic)
        if cid is None:
            raise KeyError(f"topic {topic!r} is not registered; call channel() first")
        log_ns = _ns(log_time_s)
        pub_ns = log_ns if publish_time_s is None else _ns(publish_time_s)
        with self._lock:
            writer = self._require_open()
            sequence = self._sequence
            writer.add_message(cid, log_ns, payload, pub_ns, sequence[cid])
            sequence[cid] += 1
            self._maybe_cut()

    def write_many(self, messages: list[tuple[str, bytes, float, float]]) -> None:
        """:meth:`write` of ``(topic, payload, log_time_s, publish_time_s)`` each, under one lock."""
        channels, sequence = self._channels, self._sequence
        rows = []
        with self._lock:
            writer = self._require_open()
            try:
                for topic, payload, log_time_s, publish_time_s in messages:
                    cid = channels.get(topic)
                    if cid is None:
                        raise KeyError(f"topic {topic!r} is not registered; call channel() first")
                    log_ns, pub_ns = round(log_time_s * 1e9), round(publish_time_s * 1e9)
                    if log_ns < 0 or pub_ns < 0:
                        _ns(min(log_time_s, publish_time_s))  # raises, naming the time
                    rows.append((cid, log_ns, payload, pub_ns, sequence[cid]))
                    sequence[cid] += 1
            finally:  # the messages before a bad one are written, as one write() each would have
                writer.add_messages(rows)
            self._maybe_cut()

    def _maybe_cut(self) -> None:
        if self.flush_interval_s is not None:
            now = time.monotonic()
            if now - self._last_flush >= self.flush_interval_s:
                self._writer.flush()
                self._last_flush = now

    def write_json(self, topic: str, obj: Any, t: float, schema_name: str = "",
                   json_schema: Mapping[str, Any] | None = None) -> None:
        """Append ``obj`` as JSON at time ``t`` [s] (diagnostics, events); registers the topic."""
        if topic not in self._channels:
            self.channel(topic, schema_name or topic, json_schema, message_encoding=ENCODING_JSON)
        self.write(topic, encode_json(obj), t, t)

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       t: float | None = None, salvage: bool = False) -> None:
        """Attach a file (figures, summaries) at time ``t`` [s] (default: now). ``salvage``: also
        after a write error, if the disk still takes it (no error; :attr:`attachments_on_disk`)."""
        ns = _ns(time.time() if t is None else t)
        with self._lock:
            self._require_open().add_attachment(create_time=ns, log_time=ns, name=name,
                                                media_type=media_type, data=data, salvage=salvage)

    def cut(self) -> None:
        """Close the open chunk and hand it to the writer's thread (without waiting for the disk)."""
        with self._lock:
            self._require_open().flush()
            self._last_flush = time.monotonic()

    def wait(self) -> None:
        """Block until every closed chunk is on disk (the open one stays open)."""
        with self._lock:
            self._require_open().wait()

    def flush(self) -> None:
        """Write the open chunk now and wait until it is on disk (a crash after this loses
        nothing written before it)."""
        with self._lock:
            writer = self._require_open()
            writer.flush()
            writer.wait()
            self._last_flush = time.monotonic()


# ---------------------------------------------------------------------- reading


@dataclass(frozen=True, slots=True)
class LoggedMessage:
    """One message read back.

    Attributes
    ----------
    topic : str
    log_time_s, publish_time_s : float
        [s], from the file's nanoseconds.
    data : bytes
    encoding : str
        The channel's message encoding (``msgpack``, ``json``, ...).
    sequence : int
    """

    topic: str
    log_time_s: float
    publish_time_s: float
    data: bytes
    encoding: str
    sequence: int = 0

    def decode(self) -> Any:
        """The payload as Python objects (msgpack or json); raises ValueError otherwise."""
        if self.encoding == ENCODING_MSGPACK:
            return msgpack.unpackb(self.data, raw=False, strict_map_key=False)
        if self.encoding == ENCODING_JSON:
            return json.loads(self.data)
        raise ValueError(f"cannot decode message encoding {self.encoding!r}")


@dataclass(frozen=True, slots=True)
class LoggedChannel:
    """A channel and its schema (``schema_name`` empty and ``schema`` None when schemaless)."""

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema: Any


@dataclass
class LogContents:
    """What :func:`read_messages` found in a file.

    ``truncated`` is True when the file does not end with a footer (a killed writer, a partial
    copy); ``error`` then says where reading stopped. Everything before that point is returned.
    """

    path: Path
    profile: str = ""
    library: str = ""
    channels: dict[str, LoggedChannel] = field(default_factory=dict)
    messages: list[LoggedMessage] = field(default_factory=list)
    attachments: dict[str, tuple[str, bytes]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    error: str | None = None

    @property
    def counts(self) -> Counter[str]:
        """Messages per topic."""
        return Counter(m.topic for m in self.messages)

    def topic(self, topic: str) -> list[LoggedMessage]:
        """Messages of one topic, in file order."""
        return [m for m in self.messages if m.topic == topic]

    @property
    def config_text(self) -> str | None:
        """The attached configuration text, if any."""
        item = self.attachments.get(CONFIG_ATTACHMENT)
        return item[1].decode() if item else None


class _Collect:
    """A :class:`fleet.log.mcapscan.ScanSink` that keeps everything in a :class:`LogContents`."""

    def __init__(self, out: LogContents, wanted: set[str] | None) -> None:
        self.out = out
        self.wanted = wanted
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.by_id: dict[int, LoggedChannel] = {}
        self.unknown_channel = False

    def header(self, profile: str, library: str) -> None:
        self.out.profile, self.out.library = profile, library

    def schema(self, schema_id: int, name: str, encoding: str, data: bytes) -> None:
        self.schemas[schema_id] = (name, encoding, data)

    def channel(self, channel_id: int, schema_id: int, topic: str, message_encoding: str) -> None:
        sc = self.schemas.get(schema_id)
        schema: Any = None
        if sc is not None:
            try:
                schema = json.loads(sc[2]) if sc[1] == SCHEMA_ENCODING_JSONSCHEMA else sc[2]
            except ValueError:
                schema = sc[2]
        ch = LoggedChannel(topic, message_encoding, sc[0] if sc else "", sc[1] if sc else "", schema)
        self.by_id[channel_id] = ch
        self.out.channels.setdefault(topic, ch)

    def message(self, channel_id: int, sequence: int, log_time_ns: int, publish_time_ns: int, data: bytes) -> None:
        ch = self.by_id.get(channel_id)
        if ch is None:
            self.unknown_channel = True
            return
        if self.wanted is None or ch.topic in self.wanted:
            self.out.messages.append(LoggedMessage(ch.topic, log_time_ns * 1e-9, publish_time_ns * 1e-9, data,
                                                   ch.message_encoding, sequence))

    def attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int) -> None:
        self.out.attachments[name] = (media_type, data)

    def metadata_record(self, name: str, values: dict[str, str]) -> None:
        self.out.metadata[name] = dict(values)


def read_messages(path: str | os.PathLike[str], topics: Iterable[str] | None = None,
                  progress: Callable[[int], None] | None = None) -> LogContents:
    """Read every record of an MCAP file sequentially, tolerating a truncated end.

    Reads in file order without the index (:func:`fleet.log.mcapscan.scan_mcap`), so a file
    whose writer was killed is read up to its last complete chunk and reported with
    ``truncated=True``.

    Parameters
    ----------
    path : path
    topics : iterable of str, optional
        Keep only these topics' messages (channels, attachments and metadata are always read).
    progress : callable, optional
        Called with the number of bytes read so far, every few megabytes and at the end (for
        progress bars on long reads).

    Raises
    ------
    OSError
        The file cannot be opened.
    """
    out = LogContents(path=Path(path))
    sink = _Collect(out, None if topics is None else set(topics))
    result = scan_mcap(path, sink, progress)
    out.truncated = not result.complete
    out.error = result.error
    return out
