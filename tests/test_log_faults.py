"""A log that cannot be written (issue 14, item 3): every write checked, the robots stopped, the
log finished as far as the disk allows, one line and exit 3.

In-process: the writer on an in-memory "disk" that fails as a full disk (ENOSPC), a failing
device (EIO), a file size limit (EFBIG, after a partial write) or a closed file does; the
recorder on ``/dev/full``; the run log's bookkeeping; the control loop (virtual time) told of a
fault by its ``fault_check``. As processes: ``fleet-controller`` whose log sits under a 150 KiB
file size limit (``RLIMIT_FSIZE`` set for the child only: no privileges needed), and one whose
log is ``/dev/full``.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
import yaml
from conftest import REPO, agent_children, lab_raw, unique_fleet_id, wait_until
from mcap.reader import make_reader
from test_controller_e2e import gone

from fleet.config import parse_config
from fleet.errors import RuntimeFault
from fleet.log.layout import EVENTS_TOPIC, SUMMARY_ATTACHMENT, summary_path_for
from fleet.log.mcapscan import scan_mcap
from fleet.log.mcapwrite import LogWriteError, McapWriter
from fleet.log.recorder import McapRecorder, read_messages
from fleet.log.runlog import LOG_FAULT, McapRunLog
from fleet.net import wire
from fleet.run.protocol import STOP_ROUNDS, Fault
from fleet.run.virtual import run_virtual

# --------------------------------------------------------------------------- an in-memory disk


class Disk(io.RawIOBase):
    """A file on a disk of ``capacity`` bytes: a write past it takes what fits and the next one
    fails with ``error`` (as ENOSPC on a full filesystem or EFBIG under a file size limit do).
    ``fail_at``: instead, the write that would cross this offset fails at once (EIO), taking
    nothing. ``truncate`` frees space, as on a real filesystem."""

    def __init__(self, capacity: int = 1 << 40, error: int = errno.ENOSPC, fail_at: int | None = None,
                 can_truncate: bool = True) -> None:
        self.data = bytearray()
        self.pos = 0
        self.capacity = capacity
        self.error = error
        self.fail_at = fail_at
        self.can_truncate = can_truncate

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        b = bytes(b)
        if self.fail_at is not None and self.pos + len(b) > self.fail_at:
            self.fail_at = None  # once
            raise OSError(self.error, os.strerror(self.error))
        room = self.capacity - self.pos
        if room <= 0:
            raise OSError(self.error, os.strerror(self.error))
        n = min(room, len(b))
        self.data[self.pos:self.pos + n] = b[:n]
        self.pos += n
        return n

    def truncate(self, size=None) -> int:
        if not self.can_truncate:
            raise OSError(errno.EIO, "cannot truncate")
        del self.data[size:]
        return size

    def seek(self, pos, whence=0) -> int:
        self.pos = pos
        return pos


class NoTruncate:
    """A stream with ``write`` only (a pipe, say): what a failed write left stays."""

    def __init__(self, disk: Disk) -> None:
        self.disk = disk

    def write(self, b) -> int:
        return self.disk.write(b)


class ClosedAfter:
    """A file that is closed under the writer after ``n`` writes (``ValueError``, as io says)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.data = bytearray()

    def write(self, b) -> int:
        if self.n <= 0:
            raise ValueError("write to closed file")
        self.n -= 1
        self.data += bytes(b)
        return len(b)


CHUNK = 4096


def _start(stream) -> tuple[McapWriter, int]:
    w = McapWriter(stream, chunk_size=CHUNK, compression="none")
    w.start("fleet", "test")
    sid = w.register_schema("S", "jsonschema", json.dumps({"type": "object"}).encode())
    return w, w.register_channel("t", "msgpack", sid)


def _chunk_ends(n_chunks: int) -> list[int]:
    """File size after each of the first chunks, on a disk with room (the writes are deterministic)."""
    disk = Disk()
    w, cid = _start(disk)
    ends = []
    i = 0
    while len(ends) < n_chunks:
        w.add_message(cid, i, b"m" * 60, i, i)
        i += 1
        if w._chunk.buf == bytearray():  # a chunk was just handed over
            w.wait()
            ends.append(len(disk.data))
    w.finish()
    return ends


def _fill(w: McapWriter, cid: int, n: int = 2000) -> LogWriteError:
    """Messages until the writer reports the fault on this (the caller's) thread."""
    with pytest.raises(LogWriteError) as caught:
        for i in range(n):
            w.add_message(cid, i, b"m" * 60, i, i)
            if i % 20 == 0:
                w.wait()
    return caught.value


def _library_reads(data: bytes) -> tuple[int, int]:
    """(statistics.message_count, messages iterated) through the mcap library's indexed reader."""
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    return summary.statistics.message_count, sum(1 for _ in reader.iter_messages())


class _Count:
    def __init__(self) -> None:
        self.messages = 0
        self.attachments: list[str] = []

    def message(self, *a) -> None:
        self.messages += 1

    def attachment(self, name, *a) -> None:
        self.attachments.append(name)

    def __getattr__(self, name):
        return lambda *a: None


def _scan(tmp_path: Path, data: bytes):
    path = tmp_path / "f.mcap"
    path.write_bytes(data)
    sink = _Count()
    return scan_mcap(path, sink), sink


# --------------------------------------------------------------------------- the writer


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EFBIG])
def test_a_full_disk_cuts_the_failed_chunk_off_and_the_file_is_finished_with_what_is_on_disk(tmp_path, code):
    ends = _chunk_ends(4)
    disk = Disk(capacity=ends[2] + 3000, error=code)  # chunk 4 (4 KiB) fails half-way; the footer fits
    w, cid = _start(disk)
    exc = _fill(w, cid)
    assert exc.errno == code and exc.code == errno.errorcode[code]
    assert w.failed and len(disk.data) == ends[2]  # the partial chunk was cut off again
    with pytest.raises(LogWriteError):
        w.finish()
    assert w.footer_written
    data = bytes(disk.data)
    # the file is a finished MCAP of exactly the chunks on disk, indexes included
    assert _library_reads(data) == (w.messages_on_disk, w.messages_on_disk)
    assert 0 < w.messages_on_disk < w.messages and w.disk_counts() == {cid: w.messages_on_disk}
    result, sink = _scan(tmp_path, data)
    assert result.complete and sink.messages == w.messages_on_disk


def test_no_room_for_the_footer_leaves_the_file_ending_on_its_last_whole_chunk(tmp_path):
    ends = _chunk_ends(4)
    disk = Disk(capacity=ends[2] + 40)
    w, cid = _start(disk)
    _fill(w, cid)
    with pytest.raises(LogWriteError):
        w.finish()
    assert not w.footer_written and len(disk.data) == ends[2]
    result, sink = _scan(tmp_path, bytes(disk.data))
    assert not result.complete and result.error == "no footer"  # a clean end: no partial record
    assert sink.messages == w.messages_on_disk > 0


def test_an_io_error_and_the_data_after_it_never_leave_a_gap(tmp_path):
    ends = _chunk_ends(4)
    disk = Disk(error=errno.EIO, fail_at=ends[1] + 10)  # one write fails; the device works again after
    w, cid = _start(disk)
    exc = _fill(w, cid)
    assert exc.errno == errno.EIO
    for i in range(500):  # a caller that goes on: every chunk refused, nothing more taken as data
        with contextlib.suppress(LogWriteError):
            w.add_message(cid, 10_000 + i, b"late" * 10, 10_000 + i)
    with pytest.raises(LogWriteError):
        w.finish()
    data = bytes(disk.data)
    count, iterated = _library_reads(data)
    assert count == iterated == w.messages_on_disk
    reader = make_reader(io.BytesIO(data))
    times = [m.log_time for _, _, m in reader.iter_messages()]
    assert times == list(range(len(times)))  # a prefix of what was written, no hole, nothing after


def test_salvaged_attachment_lands_when_it_fits_and_yields_to_the_footer_when_not(tmp_path):
    ends = _chunk_ends(4)
    for size, kept in ((200, True), (2600, False)):
        disk = Disk(capacity=ends[2] + 3000)
        w, cid = _start(disk)
        _fill(w, cid)
        w.add_attachment(1, 1, "summary.json", "application/json", b"x" * size, salvage=True)  # no raise
        with pytest.raises(LogWriteError):
            w.finish()
        assert w.footer_written, size
        assert (w.attachments_on_disk == ("summary.json",)) == kept, size
        reader = make_reader(io.BytesIO(bytes(disk.data)))
        assert [a.name for a in reader.iter_attachments()] == (["summary.json"] if kept else [])
        assert reader.get_summary().statistics.attachment_count == int(kept)


def test_without_truncate_a_partial_chunk_stays_and_nothing_is_written_after_it(tmp_path):
    ends = _chunk_ends(4)
    disk = Disk(capacity=ends[2] + 3000)
    w, cid = _start(NoTruncate(disk))
    _fill(w, cid)
    size = len(disk.data)
    assert size > ends[2]  # the partial chunk
    w.add_attachment(1, 1, "summary.json", "application/json", b"x" * 10, salvage=True)
    with pytest.raises(LogWriteError):
        w.finish()
    assert len(disk.data) == size and not w.footer_written and not w.attachments_on_disk
    result, sink = _scan(tmp_path, bytes(disk.data))
    assert not result.complete and sink.messages == w.messages_on_disk > 0


def test_a_closed_file_is_ebadf():
    w, cid = _start(ClosedAfter(3))
    exc = _fill(w, cid)
    assert exc.errno == errno.EBADF and exc.code == "EBADF" and "closed file" in exc.reason
    with pytest.raises(LogWriteError):
        w.finish()


def test_the_writer_reports_its_largest_backlog():
    w, cid = _start(Disk())
    for i in range(3 * CHUNK // 60):
        w.add_message(cid, i, b"m" * 60, i)
    w.finish()
    assert CHUNK <= w.backlog_max_bytes <= 3 * CHUNK // 60 * (60 + 31) + CHUNK and w.backlog_bytes == 0


# --------------------------------------------------------------------------- the recorder and the run log


def test_a_log_on_a_full_device_is_refused_at_open(tmp_path):
    rec = McapRecorder("/dev/full", config_text="name: x\n")
    with pytest.raises(RuntimeFault, match=r"cannot write log /dev/full: No space left on device"):
        rec.open()


def _failing_run_log(tmp_path: Path, capacity_after_open: int) -> McapRunLog:
    """A run log whose file takes ``capacity_after_open`` more bytes (then ENOSPC)."""
    rec = McapRecorder(tmp_path / "run.mcap", flush_interval_s=None, chunk_size=2048)
    rec.open()
    writer = rec._writer
    disk = Disk(capacity=capacity_after_open)
    writer.stream = disk  # the writer's thread writes on this from now on
    writer._position = writer._durable = 0
    return McapRunLog(rec, "f", [1, 2], flush_period_s=0.0)


def test_the_run_log_keeps_the_first_fault_and_counts_what_it_could_not_write(tmp_path):
    log = _failing_run_log(tmp_path, 6000)
    cmd = wire.Command(1, 1.0, 0.1, 0.0)
    sent = [(1, wire.encode_command(cmd), 1.0, cmd), (2, wire.encode_command(cmd), 1.0, cmd)]
    for k in range(400):
        log.commands(1.0 + k, sent)
        log.event(1.0 + k, "x", k=k)
        log.flush_point()
        with contextlib.suppress(LogWriteError):
            log.recorder.wait()  # the writer's thread meets the fault; the run log learns of it by check()
        if log.check() is not None:
            break
    fault = log.check()
    assert fault is not None and fault.reason == LOG_FAULT == "log_fault"
    assert "ENOSPC" in fault.message and "No space left on device" in fault.message and "run.mcap" in fault.message
    before = log.dropped
    log.commands(999.0, sent)
    log.event(999.0, "after")
    assert log.dropped == before + 3  # counted, not written (no gap: nothing after the fault)
    on_disk = log.commands_on_disk()
    assert 0 < on_disk < 2 * (k + 1)
    with pytest.raises(LogWriteError):
        log.recorder.close()


def test_a_healthy_run_log_reports_no_fault(tmp_path):
    with McapRecorder(tmp_path / "ok.mcap", flush_interval_s=None) as rec:
        log = McapRunLog(rec, "f", [1], flush_period_s=0.0)
        log.event(1.0, "x")
        log.flush_point()
        rec.wait()
        assert log.check() is None and log.dropped == 0


# --------------------------------------------------------------------------- the loop (virtual time)


class Capture:
    """A run sink that keeps commands, e-stops, ticks and events."""

    def __init__(self) -> None:
        self.sent: list[tuple[float, int, wire.Command]] = []
        self.estops: list[float] = []
        self.events: list[dict] = []
        self.ticks: list[float] = []

    def commands(self, stamp, sent) -> None:
        self.sent.extend((stamp, rid, cmd) for rid, _, _, cmd in sent)

    def received(self, item) -> None:
        pass

    def estop(self, payload, t) -> None:
        self.estops.append(t)

    def tick(self, record) -> None:
        self.ticks.append(record.t)

    def event(self, t, name, **fields) -> None:
        self.events.append({"t": t, "event": name, **fields})

    def flush_point(self) -> None:
        pass


def _lab(**runtime) -> object:
    raw = lab_raw()
    raw["runtime"] = dict(runtime)
    return parse_config(raw, "", "")


def test_a_fault_reported_to_the_loop_stops_and_estops_every_robot_at_once():
    """The loop asks fault_check after every tick and wait (real and virtual time share it): from
    the fault on no tick runs, the fleet is e-stopped, STOP_ROUNDS zero commands follow, and the
    robots' stop is confirmed before the run ends (exit 3 in real time)."""
    config = _lab()
    capture = Capture()
    fault_at = 23  # ticks

    def check():
        return Fault(LOG_FAULT, "the log x cannot be written (ENOSPC: No space left on device)") \
            if len(capture.ticks) >= fault_at else None

    with pytest.raises(RuntimeFault, match="ENOSPC"):
        run_virtual(config, duration_s=10.0, sink=capture, fault_check=check)
    assert len(capture.ticks) == fault_at  # no tick after the one that met the fault
    faults = [e for e in capture.events if e["event"] == "fault"]
    assert len(faults) == 1 and faults[0]["reason"] == "log_fault" and faults[0]["phase"] == "running"
    t_fault = faults[0]["t"]
    assert faults[0]["t_run"] == pytest.approx(t_fault - capture.events[0]["t0"])
    assert capture.estops == [pytest.approx(t_fault)]
    assert {c.seq for stamp, _, c in capture.sent if stamp < t_fault} <= set(range(1, fault_at + 1))
    after = [(s, c) for s, _, c in capture.sent if c.seq > fault_at]  # the stop rounds
    assert len(after) == 3 * STOP_ROUNDS and all(c.v == 0.0 and c.w == 0.0 and s >= t_fault for s, c in after)
    stop = next(e for e in capture.events if e["event"] == "stop")
    assert stop["reason"] == "log_fault" and stop["exit_code"] == 3
    confirmed = next(e for e in capture.events if e["event"] == "stops_confirmed")
    assert confirmed["confirmed"] and confirmed["unconfirmed"] == []
    assert confirmed["wait_s"] < 0.2  # e-stopped agents report `stopped` at once


# --------------------------------------------------------------------------- processes

FSIZE_LIMIT = 150 * 1024


def _grid_config(tmp_path: Path, n: int = 20) -> Path:
    """A generated n-robot formation (perfect links): enough log per second to fill 150 KiB in
    about 3 s, from one agent process."""
    raw = {
        "name": "grid-fault", "fleet_id": unique_fleet_id("lf"), "duration_s": 60.0, "rate_hz": 10.0,
        "formation": {"generate": "triangulated_grid", "n": n, "spacing": 1.5, "seed": 0},
        "robot_model": "amigobot", "reference_velocity": ["0.1", "0.1*cos(0.1*t)"],
        "runtime": {"startup_timeout_s": 30.0},
        "logging": {"mcap": "logs/{name}-{stamp}.mcap"},
    }
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def agents_of(parent: int) -> set[int]:
    """pids of the robot-agent children of ``parent`` (grouped agents too)."""
    return set(agent_children(parent))


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _limit_file_size() -> None:  # in the child, before exec: no privileges needed
    resource.setrlimit(resource.RLIMIT_FSIZE, (FSIZE_LIMIT, FSIZE_LIMIT))


@pytest.mark.process
def test_a_log_past_a_150_kib_file_size_limit_stops_the_fleet_and_exits_3(tmp_path):
    """The log under a 150 KiB file size limit (EFBIG): exit 3, one line on stderr naming the
    fault and the run time, no traceback, no agent left; the log is readable up to the fault by
    fleet-log info; the summary (stdout and beside the log) reports the commands published but
    not in the log."""
    config = _grid_config(tmp_path)
    log = tmp_path / "run.mcap"
    cmd = [sys.executable, "-m", "fleet.cli.controller", "--config", str(config), "--log", str(log),
           "--robots-per-agent", "20", "--quiet", "--json"]
    with open(tmp_path / "out", "wb") as out, open(tmp_path / "err", "wb") as err:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=_env(), cwd=tmp_path,
                                preexec_fn=_limit_file_size)
        agents: set[int] = set()
        try:
            while proc.poll() is None:
                agents |= agents_of(proc.pid)
                wait_until(lambda: proc.poll() is not None, 0.2)
        finally:
            if proc.poll() is None:
                proc.kill()
    stderr = (tmp_path / "err").read_text()
    assert proc.returncode == 3, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    line = lines[0]
    assert line.startswith("fleet-controller: error: the log ") and "EFBIG" in line and "s of the run" in line, line
    assert agents and wait_until(lambda: all(gone(p) for p in agents), 3.0), "an agent was left behind"
    assert log.stat().st_size <= FSIZE_LIMIT

    summary = json.loads((tmp_path / "out").read_text())
    fault = summary["log_fault"]
    assert summary["stopped_by"] == "log_fault" and fault["error"] == "EFBIG"
    assert f"at {fault['t_run']:.1f} s of the run" in line and 0.5 < fault["t_run"] < 30
    assert summary["commands_published"] - summary["commands_logged"] == summary["commands_unlogged"] > 0
    assert f"{summary['commands_unlogged']} of {summary['commands_published']} commands" in line
    assert summary["stops_confirmed"] is True and summary["unconfirmed_robots"] == []
    assert summary["log_backlog_max_bytes"] > 0
    assert json.loads(summary_path_for(log).read_text()) == summary  # beside the log: it fits (150 KiB per file)

    # the log, up to the fault: what fleet-log info reads, and exactly the commands the summary counts
    info = subprocess.run([sys.executable, "-m", "fleet.cli.log", "info", "--json", str(log)], capture_output=True,
                          text=True, env=_env(), cwd=tmp_path, timeout=60)
    assert info.returncode == 0 and "Traceback" not in info.stderr, info.stderr
    facts = json.loads(info.stdout)
    contents = read_messages(log)
    commands = [m for m in contents.messages if m.topic.endswith("/cmd")]
    assert len(commands) == summary["commands_logged"]
    assert facts["messages"] == len(contents.messages) > 0
    if fault["log_finished"]:  # the summary section and footer fitted after the failed chunk was cut off
        assert not contents.truncated
        with open(log, "rb") as f:
            assert make_reader(f).get_summary().statistics.message_count == len(contents.messages)
    else:
        assert contents.truncated and contents.error == "no footer"
    if fault["summary_in_log"]:
        assert json.loads(contents.attachments[SUMMARY_ATTACHMENT][1])["log_fault"]["error"] == "EFBIG"
    # nothing after the fault: the log's last tick is before it, no stop event, no e-stop recorded
    events = [json.loads(m.data) for m in contents.messages if m.topic == EVENTS_TOPIC]
    assert not [e for e in events if e["event"] in ("stop", "fault")]
    last_cmd = max(msgpack.unpackb(m.data)["stamp"] for m in commands)
    assert last_cmd < fault["t"]
    for topic in {m.topic for m in commands}:  # the commands on disk have no gap: seq 1, 2, ... per robot
        seqs = [msgpack.unpackb(m.data)["seq"] for m in commands if m.topic == topic]
        assert seqs == list(range(1, len(seqs) + 1)), topic


@pytest.mark.process
def test_a_log_on_a_full_device_exits_3_before_anything_moves(tmp_path):
    raw = lab_raw()
    raw["fleet_id"] = unique_fleet_id()
    config = tmp_path / "lab.yaml"
    config.write_text(yaml.safe_dump(raw))
    cmd = [sys.executable, "-m", "fleet.cli.controller", "--config", str(config), "--log", "/dev/full", "--quiet"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(), cwd=tmp_path)
    children: set[int] = set()
    while proc.poll() is None:
        children |= agents_of(proc.pid)
        wait_until(lambda: proc.poll() is not None, 0.005)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 3 and not children, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "cannot write log /dev/full: No space left on device" in lines[0], err
    assert out == "" and not Path("/dev/full.summary.json").exists()
