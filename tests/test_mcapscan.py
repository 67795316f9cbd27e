"""fleet.log.mcapscan against the mcap library's own reader, and on damaged files."""

from __future__ import annotations

import io
import json
import struct

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from fleet.log.mcapscan import scan_mcap
from fleet.log.recorder import read_messages


class Collect:
    def __init__(self):
        self.messages, self.channels, self.schemas, self.attachments, self.metadata = [], {}, {}, {}, {}
        self.header_seen = None

    def header(self, profile, library):
        self.header_seen = (profile, library)

    def schema(self, schema_id, name, encoding, data):
        self.schemas[schema_id] = (name, encoding, data)

    def channel(self, channel_id, schema_id, topic, message_encoding):
        self.channels[channel_id] = (schema_id, topic, message_encoding)

    def message(self, channel_id, sequence, log_time_ns, publish_time_ns, data):
        self.messages.append((self.channels[channel_id][1], sequence, log_time_ns, publish_time_ns, bytes(data)))

    def attachment(self, name, media_type, data, log_time_ns):
        self.attachments[name] = (media_type, data, log_time_ns)

    def metadata_record(self, name, values):
        self.metadata[name] = values


def _write(compression, chunk_size=1024, n=600) -> bytes:
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=chunk_size, compression=compression)
    w.start("fleet", "test")
    w.add_metadata("fleet", {"mode": "virtual", "law": "fixed_time_ppc"})
    w.add_attachment(create_time=5, log_time=7, name="config.yaml", media_type="application/yaml", data=b"a: 1\n")
    sid = w.register_schema("s", "jsonschema", json.dumps({"type": "object"}).encode())
    chans = [w.register_channel(f"fleet/lab/robot/{k}/state", "msgpack", sid) for k in (1, 2, 3)]
    raw = w.register_channel("/raw", "json", 0)
    for i in range(n):
        w.add_message(chans[i % 3], log_time=1_000 + i, publish_time=900 + i, data=bytes([i % 251]) * (i % 40),
                      sequence=i)
        if i % 97 == 0:
            w.add_message(raw, log_time=1_000 + i, publish_time=1_000 + i, data=b'{"i": %d}' % i, sequence=i)
    w.finish()
    return buf.getvalue()


def _reference(data: bytes):
    reader = make_reader(io.BytesIO(data))
    return [(ch.topic, m.sequence, m.log_time, m.publish_time, bytes(m.data))
            for _, ch, m in reader.iter_messages(log_time_order=False)]


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_scan_gives_the_mcap_readers_messages(tmp_path, compression):
    data = _write(compression)
    path = tmp_path / "x.mcap"
    path.write_bytes(data)
    sink = Collect()
    result = scan_mcap(path, sink)
    assert result.complete and result.error is None and result.bytes_read == len(data)
    assert sink.messages == _reference(data)
    assert result.messages == len(sink.messages) > 600
    assert sink.header_seen == ("fleet", "test")
    assert sink.metadata == {"fleet": {"mode": "virtual", "law": "fixed_time_ppc"}}
    assert sink.attachments["config.yaml"] == ("application/yaml", b"a: 1\n", 7)
    assert [c[1] for c in sink.channels.values()] == [f"fleet/lab/robot/{k}/state" for k in (1, 2, 3)] + ["/raw"]


def test_a_file_cut_anywhere_gives_a_prefix_of_whole_chunks(tmp_path):
    data = _write(CompressionType.ZSTD, chunk_size=2048)
    whole = _reference(data)
    seen_lengths = set()
    footer_at = len(data) - 8 - 29  # the footer record (9 + 20 bytes) and the closing magic
    for cut in range(8, footer_at, 97):
        path = tmp_path / "cut.mcap"
        path.write_bytes(data[:cut])
        sink = Collect()
        result = scan_mcap(path, sink)
        assert not result.complete and result.error
        assert sink.messages == whole[:len(sink.messages)], cut
        seen_lengths.add(len(sink.messages))
    assert len(seen_lengths) > 5  # cuts in different chunks keep different numbers of messages
    assert min(seen_lengths) == 0 and max(seen_lengths) == len(whole)  # a cut in the summary section loses none


def test_a_damaged_chunk_stops_the_read_there(tmp_path):
    data = bytearray(_write(CompressionType.NONE, chunk_size=4096))
    whole = _reference(bytes(data))
    chunks, pos = [], 8
    while pos < len(data) - 8:
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            chunks.append(pos)
        pos += 9 + length
    assert len(chunks) > 4
    data[chunks[3] + 9 + 28 + 4 + 8 + 100] ^= 0xFF  # a byte of the 4th chunk's records: its CRC no longer matches
    path = tmp_path / "bad.mcap"
    path.write_bytes(bytes(data))
    sink = Collect()
    result = scan_mcap(path, sink)
    assert not result.complete and "damaged" in result.error
    assert 0 < len(sink.messages) < len(whole)
    assert sink.messages == whole[:len(sink.messages)]


def test_not_an_mcap(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"hello world, not mcap")
    result = scan_mcap(path, Collect())
    assert not result.complete and "magic" in result.error


def test_read_messages_reports_truncation_and_keeps_the_prefix(tmp_path):
    data = _write(CompressionType.ZSTD)
    path = tmp_path / "t.mcap"
    path.write_bytes(data[: int(len(data) * 0.7)])
    contents = read_messages(path)
    assert contents.truncated and contents.error
    ref = _reference(data)
    got = [(m.topic, m.sequence, round(m.log_time_s * 1e9), round(m.publish_time_s * 1e9), m.data)
           for m in contents.messages]
    assert got == ref[:len(got)] and len(got) > 0
    assert contents.channels["fleet/lab/robot/1/state"].schema == {"type": "object"}


class BatchCollect(Collect):
    """A sink taking the messages in runs (scan_mcap's batch interface)."""

    def __init__(self):
        super().__init__()
        self.runs = 0

    def message_batch(self, messages):
        self.runs += 1
        for m in messages:
            self.message(*m)


def _cut_outcomes(data: bytes, tmp_path, sink_type, cuts):
    out = []
    for cut in cuts:
        path = tmp_path / "c.mcap"
        path.write_bytes(data[:cut])
        sink = sink_type()
        result = scan_mcap(path, sink)
        out.append((result.complete, result.error, result.bytes_read, result.messages, sink.messages,
                    sorted(sink.attachments), sink.metadata))
    return out


@pytest.mark.parametrize("block", [None, 7, 300])
def test_runs_of_messages_and_any_read_block_give_the_same_scan(tmp_path, monkeypatch, block):
    import fleet.log.mcapscan as mcapscan

    data = _write(CompressionType.ZSTD, chunk_size=2048)
    cuts = [len(data), *range(8, len(data), 89)]
    reference = _cut_outcomes(data, tmp_path, Collect, cuts)  # record by record, 1 MiB blocks
    if block is not None:  # records and chunks across block ends
        monkeypatch.setattr(mcapscan, "_BLOCK", block)
    sink = BatchCollect()
    scan_mcap(_path(tmp_path, data), sink)
    assert sink.runs > 3 and len(sink.messages) > 600
    assert _cut_outcomes(data, tmp_path, BatchCollect, cuts) == reference
    assert reference[0][0] and len({r[3] for r in reference}) > 5


def _path(tmp_path, data: bytes):
    path = tmp_path / "b.mcap"
    path.write_bytes(data)
    return path


def test_a_damaged_record_inside_a_chunk_keeps_the_runs_before_it(tmp_path):
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=1 << 20, compression=CompressionType.NONE, enable_crcs=False)
    w.start("fleet", "test")
    cid = w.register_channel("/a", "json", 0)
    for i in range(50):
        w.add_message(cid, log_time=i, publish_time=i, data=b"%d" % i, sequence=i)
    w.finish()
    data = bytearray(buf.getvalue())
    pos = 8
    while True:  # the chunk, then its 21st message record: its length made to run past the chunk
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            break
        pos += 9 + length
    records, before = pos + 9 + 28 + 4 + 8, 0
    for _ in range(20):
        before += data[records] == 0x05  # message records (the chunk starts with the channel's)
        records += 9 + struct.unpack_from("<Q", data, records + 1)[0]
    struct.pack_into("<Q", data, records + 1, 1 << 24)
    outcomes = []
    for sink in (Collect(), BatchCollect()):
        result = scan_mcap(_path(tmp_path, bytes(data)), sink)
        outcomes.append((result.complete, result.error, result.messages, sink.messages))
    assert outcomes[0] == outcomes[1]
    assert "damaged" in outcomes[0][1] and outcomes[0][2] == before == len(outcomes[0][3]) > 15


def test_a_scan_limited_to_a_size_reads_what_a_file_cut_there_holds(tmp_path):
    """``limit`` (the two scans of a split read stop at the size the file had at the start):
    the same records and outcome as a copy of the file cut at that size, at any size."""
    data = _write(CompressionType.ZSTD, chunk_size=2048)
    whole = _path(tmp_path, data)
    cuts = [len(data), len(data) + 100, *range(0, len(data), 211)]
    for cut, reference in zip(cuts, _cut_outcomes(data, tmp_path, Collect, cuts)):
        sink = Collect()
        result = scan_mcap(whole, sink, limit=cut)
        assert (result.complete, result.error, result.bytes_read, result.messages, sink.messages,
                sorted(sink.attachments), sink.metadata) == reference, cut
