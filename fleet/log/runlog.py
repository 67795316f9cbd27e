"""Run sinks that write: the MCAP run log (:class:`McapRunLog`) and a tee of several sinks.

:class:`McapRunLog` writes what the control loop hands it in the layout of
:mod:`fleet.log.layout`: commands as sent, received samples at their receive times (published
at their own stamps), e-stops, one diagnostics record per tick and the run's events.

Every write is checked. The first :class:`fleet.log.mcapwrite.LogWriteError` (a full disk, EIO,
a file size limit, a closed file, a backlog the disk does not keep up with) is kept as
:attr:`McapRunLog.fault`, and from then on records are counted (:attr:`McapRunLog.dropped`), not
written: the log ends at the fault, with no gap. The loop asks :meth:`McapRunLog.check` (a
:class:`fleet.run.protocol.Fault` or None) after every tick and every wait, and stops the robots.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from fleet.log.layout import DIAGNOSTICS_TOPIC, EVENTS_TOPIC, run_channels, stamp_of
from fleet.log.mcapwrite import LogWriteError
from fleet.log.recorder import McapRecorder
from fleet.log.summary import json_ready
from fleet.net import wire
from fleet.net.samples import Received, received_many_of
from fleet.run.protocol import Fault

__all__ = ["McapRunLog", "Tee", "LOG_FAULT", "describe_log_error"]

#: The fault reason of a log that cannot be written (the ``fault`` event's ``reason``, ``stopped_by``).
LOG_FAULT = "log_fault"


class McapRunLog:
    """The run's records on an open :class:`fleet.log.recorder.McapRecorder`.

    Parameters
    ----------
    recorder : open recorder (the caller owns and closes it).
    fleet_id, robot_ids : the fleet (every robot's channels are registered up front).
    flush_period_s : write the open chunk at the first flush point this long after the previous
        write [s] (right after a tick, so compression never runs just before one, and a SIGKILL
        loses at most this much of the log); None leaves chunking to the recorder.
    """

    def __init__(self, recorder: McapRecorder, fleet_id: str, robot_ids: Sequence[int],
                 flush_period_s: float | None = None) -> None:
        self.recorder = recorder
        self.fleet_id = fleet_id
        self.topics: set[str] = set()
        for ch in run_channels(fleet_id, robot_ids):
            recorder.channel(ch.topic, ch.schema_name, ch.schema, ch.encoding)
            self.topics.add(ch.topic)
        self.estop_topic = wire.estop_key(fleet_id)
        self.cmd_topics = {rid: wire.cmd_key(fleet_id, rid) for rid in robot_ids}
        self.unrecorded = 0  # samples on keys of robots not in the configuration
        self.flush_period_s = flush_period_s
        self._next_flush = time.monotonic() + (flush_period_s or 0.0)
        #: the first write error (None while every write succeeds); records after it are dropped
        self.fault: LogWriteError | None = None
        self.dropped = 0  # records not written because the log had failed

    # ------------------------------------------------------------------ faults

    def _failed(self, exc: LogWriteError, records: int) -> None:
        if self.fault is None:
            self.fault = exc
        self.dropped += records

    def check(self) -> Fault | None:
        """The log's fault for the loop (None while all is well): a write error met on this
        thread, or one the writer's thread met since (asked without writing)."""
        if self.fault is None:
            try:
                self.recorder.check()
            except LogWriteError as exc:
                self.fault = exc
        if self.fault is None:
            return None
        return Fault(LOG_FAULT, describe_log_error(self.fault, self.recorder.path))

    # ------------------------------------------------------------------ records

    def commands(self, stamp: float, sent) -> None:
        if self.fault is not None:
            self.dropped += len(sent)
            return
        topics = self.cmd_topics
        try:
            self.recorder.write_many([(topics[rid], payload, sent_at, stamp) for rid, payload, sent_at, _ in sent])
        except LogWriteError as exc:
            self._failed(exc, len(sent))

    def received(self, item: Received) -> None:
        """A state, link batch or truth sample, at its receive time, published at its stamp."""
        self.received_many([item])

    def received_many(self, items: list[Received]) -> None:
        """:meth:`received` of each sample, in order, in one write."""
        topics = self.topics
        rows = []
        for item in items:
            key = item.key
            if key not in topics:
                self.unrecorded += 1
                continue
            message = item.message  # decoded once by the loop (or in process): its stamp, not a second decode
            if message is None:
                stamp = stamp_of(item.payload, item.t)
            else:
                stamp = message["stamp"] if type(message) is dict else message.stamp
                if not 0.0 <= stamp < 1e12:  # the rule of stamp_of: a usable publish time, else the receive time
                    stamp = item.t
            rows.append((key, item.payload, item.t, stamp))
        if not rows:
            return
        if self.fault is not None:
            self.dropped += len(rows)
            return
        try:
            self.recorder.write_many(rows)
        except LogWriteError as exc:
            self._failed(exc, len(rows))

    def estop(self, payload: bytes, t: float) -> None:
        self._write(self.estop_topic, payload, t)

    def tick(self, record) -> None:
        if self.fault is not None:
            self.dropped += 1
            return
        try:
            self.recorder.write_json(DIAGNOSTICS_TOPIC, record.diagnostics(), record.t)
        except LogWriteError as exc:
            self._failed(exc, 1)

    def event(self, t: float, name: str, **fields: Any) -> None:
        if self.fault is not None:
            self.dropped += 1
            return
        try:
            self.recorder.write_json(EVENTS_TOPIC, json_ready({"t": t, "event": name, **fields}), t)
        except LogWriteError as exc:
            self._failed(exc, 1)

    def _write(self, topic: str, payload: bytes, t: float) -> None:
        if self.fault is not None:
            self.dropped += 1
            return
        try:
            self.recorder.write(topic, payload, t, t)
        except LogWriteError as exc:
            self._failed(exc, 1)

    def flush_point(self) -> None:
        if self.flush_period_s is None or self.fault is not None:
            return
        now = time.monotonic()
        if now >= self._next_flush:
            self._next_flush = now + self.flush_period_s
            try:
                self.recorder.cut()  # hand the open chunk to the writer's thread; never wait for the disk here
            except LogWriteError as exc:
                self._failed(exc, 0)

    def commands_on_disk(self) -> int:
        """Commands the file holds (in chunks written whole)."""
        counts = self.recorder.disk_counts()
        return sum(counts.get(topic, 0) for topic in self.cmd_topics.values())


def describe_log_error(exc: LogWriteError, path) -> str:
    """One line for a log that cannot be written: ``the log PATH cannot be written (ENOSPC: No
    space left on device)``."""
    return f"the log {path} cannot be written ({exc.code}: {exc.reason})"


class Tee:
    """Hand every record to several sinks, in order."""

    #: each sink gets what it takes (:func:`fleet.net.samples.received_many_of`)
    takes_rows = True

    def __init__(self, *sinks) -> None:
        self.sinks = sinks
        self._received_many = [received_many_of(s) for s in sinks]

    def commands(self, stamp: float, sent) -> None:
        for s in self.sinks:
            s.commands(stamp, sent)

    def received(self, item: Received) -> None:
        self.received_many([item])

    def received_many(self, items: list[Received]) -> None:
        for many in self._received_many:
            many(items)

    def estop(self, payload: bytes, t: float) -> None:
        for s in self.sinks:
            s.estop(payload, t)

    def tick(self, record) -> None:
        for s in self.sinks:
            s.tick(record)

    def event(self, t: float, name: str, **fields: Any) -> None:
        for s in self.sinks:
            s.event(t, name, **fields)

    def flush_point(self) -> None:
        for s in self.sinks:
            s.flush_point()
