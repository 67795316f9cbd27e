"""fleet.log.mcapwrite: files the mcap library reads (indexes included), errors on the caller's thread."""

from __future__ import annotations

import errno
import io
import json
import threading

import pytest
from mcap.reader import make_reader

from fleet.log.mcapscan import scan_mcap
from fleet.log.mcapwrite import LogWriteError, McapWriter


def _write(stream, compression="zstd", chunk_size=4096, n=3000):
    w = McapWriter(stream, chunk_size=chunk_size, compression=compression)
    w.start("fleet", "test")
    w.add_metadata("fleet", {"mode": "test"})
    sid = w.register_schema("S", "jsonschema", json.dumps({"type": "object"}).encode())
    chans = [w.register_channel(f"t{k}", "msgpack", sid) for k in range(5)]
    late = None
    for i in range(n):
        w.add_message(chans[i % 5], 1_000_000 + 7 * i, bytes([i % 256]) * (i % 50), 999_000 + 7 * i, i)
        if i == n // 2:
            late = w.register_channel("late", "json", 0, {"k": "v"})  # a channel opened mid-run
            w.add_attachment(5, 1_000_000 + 7 * i, "mid.bin", "application/octet-stream", b"abc" * 100)
        if late is not None and i % 101 == 0:
            w.add_message(late, 1_000_000 + 7 * i, b'{"i": %d}' % i, 1_000_000 + 7 * i, i)
    w.finish()
    return w


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_the_mcap_library_reads_messages_summary_and_indexes(compression):
    buf = io.BytesIO()
    w = _write(buf, compression)
    data = buf.getvalue()
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    stats = summary.statistics
    assert stats.message_count == w.messages == 3000 + 15
    assert stats.chunk_count == len(summary.chunk_indexes) > 5
    assert stats.channel_count == 6 and stats.schema_count == 1
    assert sum(stats.channel_message_counts.values()) == stats.message_count
    assert {c.compression for c in summary.chunk_indexes} == {"" if compression == "none" else compression}
    # indexed reads (chunk indexes and message indexes), in log-time order
    got = [(ch.topic, m.sequence, m.log_time, m.data) for _, ch, m in reader.iter_messages(log_time_order=True)]
    assert len(got) == stats.message_count
    assert [g[2] for g in got] == sorted(g[2] for g in got)
    first = next(g for g in got if g[0] == "t3")
    assert first == ("t3", 3, 1_000_021, bytes([3]) * 3)
    assert [a.name for a in reader.iter_attachments()] == ["mid.bin"]
    assert [m.name for m in reader.iter_metadata()] == ["fleet"]
    late = next(c for c in summary.channels.values() if c.topic == "late")
    assert late.metadata == {"k": "v"} and late.message_encoding == "json"
    # every message index entry points at its message in the chunk
    for index in summary.chunk_indexes:
        assert index.message_index_length > 0 and index.message_index_offsets


def test_messages_added_in_batches_make_the_same_file():
    # a batch of messages, across chunk boundaries and with out-of-order log times, gives the
    # bytes one call per message gives
    rows = [(1 + k % 3, 5_000_000 - 3 * k if k % 7 == 0 else 1_000_000 + 11 * k, bytes([k % 256]) * (k % 90),
             900_000 + k, k) for k in range(2000)]

    def file_of(batches):
        buf = io.BytesIO()
        w = McapWriter(buf, chunk_size=4096)
        w.start("fleet", "test")
        for k in range(3):
            w.register_channel(f"t{k}", "msgpack", 0)
        if batches:
            for i in range(0, len(rows), 333):
                w.add_messages(rows[i:i + 333])
        else:
            for row in rows:
                w.add_message(*row)
        w.finish()
        return buf.getvalue(), w.messages

    one, n_one = file_of(False)
    many, n_many = file_of(True)
    assert one == many and n_one == n_many == 2000
    reader = make_reader(io.BytesIO(many))
    assert len(reader.get_summary().chunk_indexes) > 10
    got = [(ch.id, m.log_time, m.data, m.publish_time, m.sequence)
           for _, ch, m in reader.iter_messages(log_time_order=False)]
    assert got == rows  # every message, in the order added, with its fields


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_every_message_index_entry_points_at_its_message(compression):
    # many channels per chunk, messages out of log-time order: each chunk's MessageIndex records
    # (read by the mcap library's stream reader) hold exactly its messages, one record per
    # channel, in file order, each entry at a message of that channel and log time; the chunk
    # index points at each record; the statistics count each channel's messages
    import struct as st

    import lz4.frame  # noqa: F401  (the reader's decompressors)
    import zstandard
    from mcap.records import Chunk, ChunkIndex, MessageIndex, Statistics
    from mcap.stream_reader import StreamReader

    buf = io.BytesIO()
    w = McapWriter(buf, chunk_size=20_000, compression=compression)
    w.start("fleet", "test")
    chans = [w.register_channel(f"c{k}", "msgpack", 0) for k in range(300)]
    for i in range(6000):
        w.add_message(chans[(i * 37) % 300], 10_000_000 + 1_000 * i - (5_000 if i % 3 else 0), bytes(i % 40), 0, i)
    w.finish()
    data = buf.getvalue()
    chunks, indexes, chunk_index, stats = [], {}, [], None
    position = {}
    for record in StreamReader(io.BytesIO(data), emit_chunks=True).records:
        if isinstance(record, Chunk):
            chunks.append(record)
        elif isinstance(record, MessageIndex):
            indexes.setdefault(len(chunks) - 1, []).append(record)
        elif isinstance(record, ChunkIndex):
            chunk_index.append(record)
        elif isinstance(record, Statistics):
            stats = record
    assert len(chunks) == len(chunk_index) > 10
    per_channel = {}
    for k, chunk in enumerate(chunks):
        body = zstandard.ZstdDecompressor().decompress(chunk.data, chunk.uncompressed_size) \
            if chunk.compression == "zstd" else chunk.data
        messages = {}  # offset in the chunk -> (channel, log time)
        at = 0
        while at < len(body):
            opcode, length = st.unpack_from("<BQ", body, at)
            if opcode == 5:
                cid, _, log_time = st.unpack_from("<HIQ", body, at + 9)
                messages[at] = (cid, log_time)
            at += 9 + length
        records = indexes[k]
        assert [r.channel_id for r in records] == sorted({c for c, _ in messages.values()})
        entries = 0
        for r in records:
            offsets = [off for _, off in r.records]
            assert offsets == sorted(offsets)
            for log_time, off in r.records:
                assert messages[off] == (r.channel_id, log_time)
            entries += len(r.records)
            per_channel[r.channel_id] = per_channel.get(r.channel_id, 0) + len(r.records)
        assert entries == len(messages)
        # the chunk index's offsets: a MessageIndex record of that channel at each
        offsets = chunk_index[k].message_index_offsets
        assert sorted(offsets) == [r.channel_id for r in records]
        for cid, off in offsets.items():
            opcode, _, got = st.unpack_from("<BQH", data, off)
            assert (opcode, got) == (7, cid)
            position[off] = cid
    assert sum(per_channel.values()) == 6000 and len(position) == sum(len(r) for r in indexes.values())
    assert stats.channel_message_counts == per_channel == w.disk_counts()


def test_sequential_readers_agree():
    buf = io.BytesIO()
    _write(buf)
    data = buf.getvalue()
    lib = [(ch.topic, m.log_time, m.data) for _, ch, m in make_reader(io.BytesIO(data)).iter_messages(
        log_time_order=False)]

    class Sink:
        def __init__(self):
            self.topics, self.out = {}, []

        def header(self, *a): ...
        def schema(self, *a): ...
        def attachment(self, *a): ...
        def metadata_record(self, *a): ...

        def channel(self, cid, sid, topic, enc):
            self.topics[cid] = topic

        def message(self, cid, seq, log, pub, data):
            self.out.append((self.topics[cid], log, bytes(data)))

    import tempfile
    with tempfile.NamedTemporaryFile(suffix=".mcap") as f:
        f.write(data)
        f.flush()
        sink = Sink()
        result = scan_mcap(f.name, sink)
    assert result.complete and sink.out == lib


class FailingStream:
    """Accepts ``budget`` bytes, then fails as a full disk does."""

    def __init__(self, budget: int) -> None:
        self.budget = budget
        self.written = bytearray()

    def write(self, data) -> int:
        if len(self.written) + len(data) > self.budget:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.written += bytes(data)
        return len(data)


def test_a_full_disk_is_raised_on_the_callers_thread_and_what_came_before_is_readable(tmp_path):
    stream = FailingStream(20_000)
    w = McapWriter(stream, chunk_size=2048)
    w.start("fleet", "test")
    cid = w.register_channel("t", "msgpack", 0)
    with pytest.raises(LogWriteError) as caught:
        for i in range(100_000):
            w.add_message(cid, i, b"x" * 40, i)
            if i % 50 == 0:
                w.wait()  # let the writer's thread meet the error
    assert caught.value.errno == errno.ENOSPC and "No space left" in str(caught.value)
    assert threading.current_thread() is threading.main_thread()
    with pytest.raises(LogWriteError):
        w.finish()
    path = tmp_path / "partial.mcap"
    path.write_bytes(bytes(stream.written))

    class Count:
        n = 0

        def message(self, *a):
            Count.n += 1

        def __getattr__(self, name):
            return lambda *a: None

    result = scan_mcap(path, Count())
    assert not result.complete and 0 < Count.n < 100_000


class SlowStream:
    def __init__(self) -> None:
        self.release = threading.Event()

    def write(self, data) -> int:
        self.release.wait()
        return len(data)


def test_a_backlog_beyond_its_bound_is_an_error_and_is_reported():
    stream = SlowStream()
    w = McapWriter(stream, chunk_size=1024, max_backlog_bytes=64 * 1024)
    w.start("fleet", "test")
    cid = w.register_channel("t", "msgpack", 0)
    backlog = []
    with pytest.raises(LogWriteError, match="behind"):
        for i in range(10_000):
            w.add_message(cid, i, b"y" * 100, i)
            backlog.append(w.backlog_bytes)
    assert max(backlog) > 32 * 1024  # what the disk had not taken, counted
    assert w.backlog_max_bytes >= max(backlog) - 1024 - 200  # the writer's own account: a chunk's resolution
    stream.release.set()
    w.wait()
    assert w.backlog_bytes == 0
