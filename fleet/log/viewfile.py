"""The Foxglove view of a run as an MCAP file: from a recorded log (``fleet-log export --format
foxglove``) or while a virtual-time run goes (``fleet-sim --mode sampled --out DIR`` writes
``DIR/run.mcap``).

Both feed :class:`fleet.log.foxglove.FleetView` -- the builders the live server of
``fleet-controller --live`` uses -- and write what it returns with the same topics, schemas and
JSON bytes, so a recording opens in Foxglove with the live layout
(``configs/foxglove-layout.json``). The file also carries the run's configuration attachment
and a ``fleet-view`` metadata record.
"""

from __future__ import annotations

import json
import marshal
import multiprocessing
import os
import pickle
from collections import Counter
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import fleet
from fleet.log.foxglove import VIEW_CHANNELS, FleetView, ViewMessage, as_logged, encode
from fleet.log.layout import (
    CONFIG_ATTACHMENT,
    CONFIG_MEDIA_TYPE,
    DIAGNOSTICS_TOPIC,
    ENCODING_JSON,
    EVENTS_TOPIC,
    SCHEMA_ENCODING_JSONSCHEMA,
    parse_robot_topic,
)
from fleet.log.mcapwrite import McapWriter
from fleet.log.recorder import encode_json
from fleet.log.summary import json_ready
from fleet.net import wire
from fleet.net.samples import Received
from fleet.worker import Worker

__all__ = ["VIEW_METADATA", "ViewFile", "ViewFileSink", "ViewFileProcess", "feed_view", "export_foxglove_mcap",
           "event_record"]

#: Name of the view file's metadata record.
VIEW_METADATA = "fleet-view"


def event_record(t: float, name: str, fields: Mapping[str, Any]) -> dict[str, Any]:
    """An event as the run log holds it (``/controller/events``): the form the view takes."""
    return json.loads(encode_json(json_ready({"t": t, "event": name, **fields})))


class ViewFile:
    """An MCAP file of the view's channels (a context manager: the file is always finished).

    Parameters
    ----------
    path : the file (its folder is created).
    metadata : the ``fleet-view`` metadata record (strings).
    config_text : the run's configuration, attached as ``config.yaml`` (None: none).
    """

    def __init__(self, path: str | os.PathLike[str], metadata: Mapping[str, str] | None = None,
                 config_text: str | None = None) -> None:
        self.path = Path(path)
        self.metadata = {k: str(v) for k, v in (metadata or {}).items()}
        self.config_text = config_text
        self.counts: Counter[str] = Counter()
        self._file = None
        self._writer: McapWriter | None = None
        self._channels: dict[str, int] = {}

    def __enter__(self) -> ViewFile:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        w = self._writer = McapWriter(self._file)
        w.start(profile="", library=f"fleet-lab {fleet.__version__} (Foxglove view)")
        w.add_metadata(VIEW_METADATA, self.metadata)
        if self.config_text:
            w.add_attachment(create_time=0, log_time=0, name=CONFIG_ATTACHMENT, media_type=CONFIG_MEDIA_TYPE,
                             data=self.config_text.encode())
        for topic, schema in VIEW_CHANNELS:
            sid = w.register_schema(schema["title"], SCHEMA_ENCODING_JSONSCHEMA,
                                    json.dumps(schema, separators=(",", ":")).encode())
            self._channels[topic] = w.register_channel(topic, ENCODING_JSON, sid)
        return self

    def write(self, messages: Iterable[ViewMessage]) -> None:
        w, channels, counts = self._writer, self._channels, self.counts
        for m in messages:
            ns = m.log_time_ns
            w.add_message(channels[m.topic], log_time=ns, publish_time=ns, data=encode(m.message),
                          sequence=counts[m.topic])
            counts[m.topic] += 1

    def __exit__(self, *exc: Any) -> None:
        try:
            if self._writer is not None:
                self._writer.finish()
        finally:
            if self._file is not None:
                self._file.close()
            self._writer = self._file = None


class ViewFileSink:
    """A run sink (:class:`fleet.run.loop.RunSink`) writing the view of a run as it goes, in the
    loop's own thread: for virtual-time runs, where nothing waits on the wall clock."""

    def __init__(self, view: FleetView, out: ViewFile) -> None:
        self.view = view
        self.out = out

    def commands(self, stamp: float, sent) -> None:
        for robot_id, payload, _, command in sent:
            self.view.command(robot_id, payload, command)

    def received(self, item: Received) -> None:
        message = item.message  # decoded by the loop: the bytes are not needed (nor encoded)
        self.view.received(item.key, as_logged(item.t), item.payload if message is None else None, message)

    def estop(self, payload: bytes, t: float) -> None:
        pass

    def tick(self, record) -> None:
        self.diagnostics(record.diagnostics(view=True))

    def diagnostics(self, record: Mapping[str, Any]) -> None:
        """A tick's diagnostics record (:meth:`fleet.run.loop.TickRecord.diagnostics`)."""
        self.out.write(self.view.tick(record))

    def event(self, t: float, name: str, **fields: Any) -> None:
        self.event_record(event_record(t, name, fields))

    def event_record(self, record: Mapping[str, Any]) -> None:
        """An event as the log holds it (:func:`event_record`)."""
        self.out.write(self.view.event(record))

    def flush_point(self) -> None:
        pass


_COMMANDS, _SAMPLE, _TICK, _EVENT, _TRUTH_ROWS, _STATE_ROWS = range(6)
#: how a sample's message travels: none (its payload), as it is (a link batch's map), a named
#: tuple's fields, a link batch's rows (wire.LinkRows: robot, stamp, rows, extras)
_RAW, _MAP, _STATE, _TRUTH, _LINK_ROWS = range(5)
_TUPLES = {wire.State: _STATE, wire.Truth: _TRUTH}
_TUPLE_TYPES = {_STATE: wire.State, _TRUTH: wire.Truth}


def _pack(batch: list) -> bytes:
    """A batch of records as bytes: marshal (the records hold plain values: numbers, strings,
    bytes, lists, tuples, maps), or pickle for a batch with a value marshal cannot write."""
    try:
        return b"M" + marshal.dumps(batch)
    except ValueError:
        return b"P" + pickle.dumps(batch, pickle.HIGHEST_PROTOCOL)


def _unpack(data: bytes) -> list:
    return marshal.loads(data[1:]) if data[:1] == b"M" else pickle.loads(data[1:])


class ViewFileProcess:
    """A run sink writing the view of a run in a child process (:class:`fleet.worker.Worker`):
    the loop's records go there a tick at a time, and the child feeds them, in the loop's order,
    to a :class:`ViewFileSink` on its own :class:`ViewFile` -- the same builders and file, on the
    machine's other core (a 100-robot view takes as long to build as the virtual run it shows).

    A context manager: leaving it, the child finishes the file (also after an error of the run);
    a child that cannot write the file raises OSError, as :class:`ViewFile` would in process.
    """

    def __init__(self, view: FleetView, path: str | os.PathLike[str], metadata: Mapping[str, str] | None = None,
                 config_text: str | None = None) -> None:
        self.view = view
        self.path = Path(path)
        self.metadata = metadata
        self.config_text = config_text
        self._batch: list[tuple] = []
        self._worker: Worker | None = None

    def __enter__(self) -> ViewFileProcess:
        method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
        self._worker = Worker(_write_view, (self.view, self.path, self.metadata, self.config_text), "fleet-view",
                              method)
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            self._worker.send(_pack(self._batch))
        except OSError:
            pass  # the child stopped: close says why
        failure = self._worker.close()
        if failure is not None and exc[0] is None:
            raise OSError(f"{self.path}: {failure}")

    def _send(self) -> None:
        batch, self._batch = self._batch, []
        try:
            self._worker.send(_pack(batch))
        except OSError:  # the child stopped (it could not write the file): why
            raise OSError(f"{self.path}: {self._worker.failure()}") from None

    # the sink interface (fleet.run.loop.RunSink)
    # records as tuples of plain values (the decoded wire messages as their fields): marshal
    # writes a tick's batch in a third of pickle's time
    def commands(self, stamp: float, sent) -> None:
        self._batch.append((_COMMANDS, [(rid, payload if command is None else None,
                                         None if command is None else tuple(command))
                                        for rid, payload, _, command in sent]))

    #: a report instant's rows go to the child as they are (one record, not one per robot)
    takes_rows = True

    def received(self, item: Received) -> None:
        message = item.message
        if message is None:
            self._batch.append((_SAMPLE, item.key, item.t, item.payload, _RAW, None))
            return
        tag = item.tag
        if tag == wire.TRUTHS:
            self._batch.append((_TRUTH_ROWS, item.t, message.keys, message.stamp, message.x.tolist(),
                                message.y.tolist(), message.theta.tolist(), message.v.tolist(), message.w.tolist()))
            return
        if tag == wire.STATES:
            self._batch.append((_STATE_ROWS, item.t, message.keys, [tuple(st) for st in message.states]))
            return
        form = _TUPLES.get(type(message))
        if form is not None:
            self._batch.append((_SAMPLE, item.key, item.t, None, form, tuple(message)))
        elif type(message) is wire.LinkRows:
            self._batch.append((_SAMPLE, item.key, item.t, None, _LINK_ROWS,
                                (message.robot, message.stamp, message.rows, message.extras)))
        else:  # a link batch's map (or another form, which then goes by pickle)
            self._batch.append((_SAMPLE, item.key, item.t, None, _MAP, message))

    def estop(self, payload: bytes, t: float) -> None:
        pass

    def tick(self, record) -> None:
        self._batch.append((_TICK, record.diagnostics(view=True)))
        self._send()

    def event(self, t: float, name: str, **fields: Any) -> None:
        # as the log holds it (JSON values): marshal would write an array field as its bytes
        self._batch.append((_EVENT, event_record(t, name, fields)))

    def flush_point(self) -> None:
        pass


def _write_view(messages: Iterable[bytes], view: FleetView, path: Path, metadata, config_text) -> None:
    """The child of :class:`ViewFileProcess`: the batches into a view file."""
    with ViewFile(path, metadata, config_text) as out:
        sink = ViewFileSink(view, out)
        for data in messages:
            for record in _unpack(data):
                kind = record[0]
                if kind == _SAMPLE:
                    _, key, t, payload, form, fields = record
                    if form <= _MAP:
                        message = fields
                    elif form == _LINK_ROWS:
                        message = wire.LinkRows(*fields)
                    else:
                        message = _TUPLE_TYPES[form](*fields)
                    view.received(key, as_logged(t), payload, message)
                elif kind == _TRUTH_ROWS:  # each robot's truth, as the robots' own samples would come
                    _, t, keys, stamp, *columns = record
                    t = as_logged(t)
                    for key, x, y, th, v, w in zip(keys, *columns):
                        view.received(key, t, None, wire.Truth(stamp, x, y, th, v, w))
                elif kind == _STATE_ROWS:
                    _, t, keys, states = record
                    t = as_logged(t)
                    for key, fields in zip(keys, states):
                        view.received(key, t, None, wire.State(*fields))
                elif kind == _COMMANDS:
                    for rid, payload, fields in record[1]:
                        view.command(rid, payload, None if fields is None else wire.Command(*fields))
                elif kind == _TICK:
                    sink.diagnostics(record[1])
                else:
                    sink.event_record(record[1])


def feed_view(view: FleetView, messages: Iterable) -> Iterable[ViewMessage]:
    """The view's messages from a log's messages (:class:`fleet.log.recorder.LoggedMessage`),
    fed in file order: the order the control loop handed them to the log."""
    fleet_id = view.fleet_id
    for msg in messages:
        topic = msg.topic
        if topic == DIAGNOSTICS_TOPIC or topic == EVENTS_TOPIC:
            try:
                obj = json.loads(msg.data)
            except ValueError:
                view.undecodable += 1
                continue
            if not isinstance(obj, dict):
                continue
            if topic == DIAGNOSTICS_TOPIC:
                if "t" in obj:
                    yield from view.tick(obj)
            else:
                yield from view.event(obj)
            continue
        parsed = parse_robot_topic(topic)
        if parsed is None or parsed[0] != fleet_id:
            continue
        if parsed[2] == wire.CMD:
            view.command(parsed[1], msg.data)
        else:
            view.received(topic, msg.log_time_s, msg.data)


def export_foxglove_mcap(log, out: str | os.PathLike[str]) -> dict[str, int]:
    """Write the Foxglove view of a recorded run (a :class:`fleet.log.reader.FleetLog`) to ``out``.

    Returns the messages written per topic. Raises LogFileError (the log has no usable
    configuration) or OSError (``out`` cannot be written).
    """
    config = log.require_config()
    view = FleetView.from_config(config)
    meta = {"source": str(log.path), "config_name": config.name, "fleet_id": config.fleet_id,
            "mode": log.mode, "law": log.law(),
            "truncated_source": json.dumps(log.truncated)}
    with ViewFile(out, meta, log.contents.config_text) as vf:
        vf.write(feed_view(view, log.messages))
    return dict(vf.counts)
