"""Reading a recorded run (``fleet-log``): the log of :mod:`fleet.log.layout`, its summary
(through the same digest the run computed its own with), link statistics, and exports (JSON
MCAP for Foxglove, CSV).

Importing this module loads neither Zenoh nor the runners. Agent and controller clocks are
wall clocks (``time.time()``); on one host they are directly comparable, so command delays are
measured as agent delivery time minus command stamp.
"""

from __future__ import annotations

import csv
import gc
import json
import math
import os
import pickle
import re
import signal
import subprocess
import sys
from array import array
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import msgspec
import numpy as np
import orjson
import yaml

from fleet.config import FleetConfig, parse_config
from fleet.errors import ConfigError, UsageError, WireError
from fleet.log.accounting import LinkAccount, Quantiles, distribution
from fleet.log.digest import RunDigest
from fleet.log.layout import (
    CONFIG_ATTACHMENT,
    DIAGNOSTICS_TOPIC,
    ENCODING_JSON,
    ENCODING_MSGPACK,
    EVENTS_TOPIC,
    MCAP_MAGIC,
    METADATA_NAME,
    SCHEMA_ENCODING_JSONSCHEMA,
    SUMMARY_ATTACHMENT,
    parse_robot_topic,
    stamp_of,
)
from fleet.log.mcapscan import ScanResult, scan_mcap
from fleet.log.mcapwrite import McapWriter
from fleet.log.recorder import LogContents, LoggedChannel, LoggedMessage
from fleet.log.summary import Trajectory, json_ready, truth_trajectory
from fleet.net import wire

__all__ = [
    "LogFileError",
    "FleetLog",
    "RobotStreams",
    "LinkStats",
    "RunWindow",
    "check_mcap",
    "read_log",
    "summary_from_log",
    "link_stats",
    "channel_stats",
    "export_json_mcap",
    "export_csv",
    "POSE_IN_FRAME_SCHEMA",
    "quaternion_from_yaw",
]


class LogFileError(UsageError):
    """The file is missing, unreadable or not an MCAP log (exit 2 for ``fleet-log``)."""


# ---------------------------------------------------------------------- reading


def check_mcap(path: str | os.PathLike[str]) -> Path:
    """Return ``path`` if it is a readable file starting with the MCAP magic, else LogFileError."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except FileNotFoundError:
        raise LogFileError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise LogFileError(f"{p}: is a directory, not an MCAP file") from None
    except OSError as exc:
        raise LogFileError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if head != MCAP_MAGIC:
        raise LogFileError(f"{p}: not an MCAP file (no MCAP magic at its start)")
    return p


@dataclass
class RobotStreams:
    """One robot's messages, each list in file order."""

    robot_id: int
    cmd: list[LoggedMessage] = field(default_factory=list)
    state: list[LoggedMessage] = field(default_factory=list)
    truth: list[LoggedMessage] = field(default_factory=list)
    link: list[LoggedMessage] = field(default_factory=list)
    other: list[LoggedMessage] = field(default_factory=list)


@dataclass(frozen=True)
class RunWindow:
    """What the summary of a real-time run is computed over.

    t0, t_end : wall times [s] of the first and last control tick (the run's t = 0 and end).
    law : the law that ran. compute_s : the run's own time [s]. source : where they came from.
    """

    t0: float
    t_end: float
    law: str
    compute_s: float
    source: str


class _DiagnosticsFields(msgspec.Struct):
    """What :meth:`fleet.log.digest.RunDigest.on_diagnostics` reads of a diagnostics record (any
    JSON value; a field absent is None, as ``dict.get`` gives it)."""

    tick: Any = None
    lateness_s: Any = None
    missed: Any = None
    compute_s: Any = None
    saturated: Any = None
    state_ages: Any = None
    foreign_ctl: Any = None


_DIAGNOSTICS_FIELDS = msgspec.json.Decoder(_DiagnosticsFields).decode


#: What each part of a split read (:func:`read_log` with ``workers=2``) does with a kind of
#: message (a kind not listed: handled in full). ``"links"``, in a second process, keeps the link
#: accounting -- commands and link batches -- and skips the rest; ``"rest"``, in the reader's
#: process, everything else (the digest: ground truth, states, the controller's records). A
#: summary's read (the ground truth reduced: the heavier half) gives the states' tally to the
#: second process too: ``"links+tally"`` and ``"rest-tally"``. ``None``: one read does all.
_PARTS: dict[str | None, dict[str, str]] = {
    None: {},
    "links": {"state": "skip", "truth": "skip", "diagnostics": "skip", "events": "skip",
              "estop": "skip", "other": "skip"},
    "links+tally": {"state": "state_tally", "truth": "skip", "diagnostics": "skip", "events": "skip",
                    "estop": "skip", "other": "skip"},
    "rest": {"cmd": "skip", "link": "skip"},
    "rest-tally": {"cmd": "skip", "link": "skip", "state": "state_digest"},
}
#: The two parts of a split read: without and with the ground truth's reduction.
_SPLITS = {False: ("links", "rest"), True: ("links+tally", "rest-tally")}
#: The parts that read in a second process (no digest there).
_SECOND = frozenset(pair[0] for pair in _SPLITS.values())


class _Route:
    """How the messages of one channel are handled (worked out once per channel, not per message)."""

    __slots__ = ("topic", "encoding", "kind", "job", "fleet", "robot", "stats", "handler", "account", "tally",
                 "kept", "digest")

    def __init__(self, topic: str, encoding: str, kind: str, fleet: str | None, robot: int | None) -> None:
        self.topic, self.encoding, self.kind, self.fleet, self.robot = topic, encoding, kind, fleet, robot
        self.job = kind  # what this read does with its messages (see FleetLog's part)
        self.stats = [0, math.inf, -math.inf]  # messages, first and last log time [s]
        self.handler = None  # FleetLog's method for this kind
        self.account: LinkAccount | None = None  # the robot's (robot topics)
        self.tally: _RobotTally | None = None
        self.kept: list | None = None  # the robot's list of this leaf, when messages are kept
        self.digest: RunDigest | None = None  # the run's digest, for this fleet's topics


@dataclass
class _RobotTally:
    """What ``fleet-log info`` counts per robot beyond its link account."""

    states: int = 0
    truth: int = 0
    state_delays: Quantiles = field(default_factory=Quantiles)


class FleetLog:
    """A recorded run, read as far as the file goes, in one pass.

    Every message is handled as it is read (:func:`fleet.log.mcapscan.scan_mcap`): counted per
    channel, its link accounting and the summary digest fed (:class:`fleet.log.digest.RunDigest`,
    built as soon as the configuration attachment is read, which the recorder writes before any
    message). With ``keep_messages`` the messages are also kept (``plot``, ``export``); without,
    ``info`` and ``summary`` read a log of any length in bounded memory.

    Build it with :func:`read_log` (from the file) or ``FleetLog(contents)`` (from what
    :func:`fleet.log.recorder.read_messages` returned).

    Attributes
    ----------
    fleet_id : str or None (from the robot topics).
    robots : dict robot id -> :class:`RobotStreams`, in id order (message lists empty unless kept).
    diagnostics, events : list of (log_time_s, dict) (without kept messages: no diagnostics, and
        only the ``stop`` events).
    metadata : the ``fleet`` metadata record (strings).
    config : the parsed configuration attachment, or None (``config_error`` says why).
    recorded_summary : the controller's ``summary.json`` attachment, or None.
    message_count : messages read.
    """

    def __init__(self, contents: LogContents | None = None, *, path: str | os.PathLike[str] | None = None,
                 keep_messages: bool = True, summarise: bool = True, part: str | None = None) -> None:
        if part not in _PARTS:
            raise ValueError(f"part must be one of {sorted(p for p in _PARTS if p)} or None, got {part!r}")
        self._part = part
        self.contents = contents if contents is not None else LogContents(path=Path(path or ""))
        self.path = self.contents.path
        self.keep_messages = bool(keep_messages)
        self.summarise = bool(summarise)
        self.fleet_id: str | None = None
        self.robots: dict[int, RobotStreams] = {}
        self.diagnostics: list[tuple[float, dict]] = []
        self.events: list[tuple[float, dict]] = []
        self.undecodable = 0
        self.metadata: dict[str, str] = {}
        self.config: FleetConfig | None = None
        self.config_error: str | None = f"the log has no {CONFIG_ATTACHMENT} attachment"
        self.recorded_summary: dict | None = None
        self.attachment_sizes: dict[str, int] = {}
        self.accounts: dict[int, LinkAccount] = {}
        self.tallies: dict[int, _RobotTally] = {}
        self.lateness = array("d")
        self.scan_result: ScanResult | None = None  # how the file's scan ended (read_log)
        self._schemas: dict[int, tuple[str, str, bytes]] = {}
        self._routes: dict[int, _Route] = {}
        self._by_topic: dict[str, _Route] = {}
        self._digest: RunDigest | None = None
        self._digest_missed = False  # a run message came before the configuration
        self._collect = contents is None and self.keep_messages
        if contents is not None:  # in memory: the same handlers, fed from the lists
            self.header(contents.profile, contents.library)
            for name, values in contents.metadata.items():
                self.metadata_record(name, values)
            for name, (media_type, data) in contents.attachments.items():
                self.attachment(name, media_type, data, 0)
            for topic, ch in contents.channels.items():
                self._route_for(topic, ch.message_encoding)
            self._handle_many([(self._route_for(msg.topic, msg.encoding), msg.log_time_s, msg.publish_time_s,
                                 msg.data, msg) for msg in contents.messages])
        self.robots = dict(sorted(self.robots.items()))

    # -------------------------------------------------------------- the scan sink

    def header(self, profile: str, library: str) -> None:
        self.contents.profile, self.contents.library = profile, library

    def schema(self, schema_id: int, name: str, encoding: str, data: bytes) -> None:
        schema: Any = data
        if encoding == SCHEMA_ENCODING_JSONSCHEMA:  # parsed once, shared by every channel of it
            try:
                schema = json.loads(data)
            except ValueError:
                schema = data
        self._schemas[schema_id] = (name, encoding, schema)

    def channel(self, channel_id: int, schema_id: int, topic: str, message_encoding: str) -> None:
        sc = self._schemas.get(schema_id)
        self.contents.channels.setdefault(
            topic, LoggedChannel(topic, message_encoding, sc[0] if sc else "", sc[1] if sc else "",
                                 sc[2] if sc else None))
        self._routes[channel_id] = self._route_for(topic, message_encoding)

    def message(self, channel_id: int, sequence: int, log_time_ns: int, publish_time_ns: int, data: bytes) -> None:
        self.message_batch([(channel_id, sequence, log_time_ns, publish_time_ns, data)])

    def message_batch(self, messages: list[tuple[int, int, int, int, bytes]]) -> None:
        """A run of message records of a chunk (:class:`fleet.log.mcapscan.ScanSink`)."""
        get = self._routes.get
        if not self._collect:
            self._handle_many([(get(cid), log_ns * 1e-9, pub_ns * 1e-9, data, None)
                               for cid, _, log_ns, pub_ns, data in messages])
            return
        items = []
        kept = self.contents.messages
        for cid, sequence, log_ns, pub_ns, data in messages:
            route = get(cid)
            msg = None
            if route is not None:
                msg = LoggedMessage(route.topic, log_ns * 1e-9, pub_ns * 1e-9, data, route.encoding, sequence)
                kept.append(msg)
            items.append((route, log_ns * 1e-9, pub_ns * 1e-9, data, msg))
        self._handle_many(items)

    def attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int) -> None:
        if name in (CONFIG_ATTACHMENT, SUMMARY_ATTACHMENT) or self.keep_messages:
            self.contents.attachments[name] = (media_type, data)
        else:  # others are listed, not held
            self.contents.attachments[name] = (media_type, b"")
        self.attachment_sizes[name] = len(data)
        if name == CONFIG_ATTACHMENT:
            self._parse_config(data)
        elif name == SUMMARY_ATTACHMENT:
            try:
                self.recorded_summary = json.loads(data)
            except ValueError:
                self.recorded_summary = None

    def metadata_record(self, name: str, values: dict[str, str]) -> None:
        self.contents.metadata[name] = dict(values)
        if name == METADATA_NAME:
            self.metadata = dict(values)

    # -------------------------------------------------------------- handlers

    def _route_for(self, topic: str, encoding: str) -> _Route:
        route = self._by_topic.get(topic)
        if route is not None:
            return route
        parsed = parse_robot_topic(topic)
        if topic == DIAGNOSTICS_TOPIC:
            route = _Route(topic, encoding, "diagnostics", None, None)
        elif topic == EVENTS_TOPIC:
            route = _Route(topic, encoding, "events", None, None)
        elif parsed is not None:
            fleet_id, rid, leaf = parsed
            self.fleet_id = self.fleet_id or fleet_id
            streams = self.robots.get(rid)
            if streams is None:
                streams = self.robots[rid] = RobotStreams(rid)
            kind = leaf if leaf in ("cmd", "state", "truth", "link") else "other"
            route = _Route(topic, encoding, kind, fleet_id, rid)
            route.account, route.tally = self._account(rid), self._tally(rid)
            if self.keep_messages:
                route.kept = getattr(streams, kind)
        elif topic.startswith(wire.PREFIX + "/") and topic.endswith("/" + wire.ESTOP) and topic.count("/") == 2:
            route = _Route(topic, encoding, "estop", topic.split("/")[1], None)
        else:
            route = _Route(topic, encoding, "other", None, None)
        route.job = _PARTS[self._part].get(route.kind, route.kind)
        route.handler = getattr(self, "_on_" + route.kind, None)  # the robots' kinds: _handle_many
        self._attach_digest(route)
        self._by_topic[topic] = route
        return route

    def _attach_digest(self, route: _Route) -> None:
        digest = self._digest
        if digest is None:
            route.digest = None
        elif route.fleet is None:
            route.digest = digest if route.kind in ("diagnostics", "events") else None
        else:
            route.digest = digest if route.fleet == digest.fleet_id else None

    def _adopt_links(self, part: _LinksPart) -> None:
        """The second part of a split read into this first part (which fed its link accounts
        nothing, nor its states' tallies if the other part had them): the same objects (the
        digest holds the accounts) take the other part's state."""
        for rid, account in part.accounts.items():
            self._account(rid).adopt(account)
        for rid, tally in part.tallies.items():
            mine = self._tally(rid)
            mine.states, mine.state_delays = tally.states, tally.state_delays
        self.undecodable += part.undecodable

    def _account(self, rid: int) -> LinkAccount:
        account = self.accounts.get(rid)
        if account is None:
            account = self.accounts[rid] = LinkAccount(rid, self.keep_messages)
        return account

    def _tally(self, rid: int) -> _RobotTally:
        tally = self.tallies.get(rid)
        if tally is None:
            tally = self.tallies[rid] = _RobotTally()
        return tally

    def _handle_many(self, items: list[tuple[_Route | None, float, float, bytes, LoggedMessage | None]]) -> None:
        """Each message in order: ``(route, log time, publish time, payload, kept message)``, the
        route None for a channel never defined. The robots' kinds are handled here, inline (a
        100-robot log is 95 % of them), the controller's through their route's handler."""
        no_digest = self._digest is None and self._part not in _SECOND  # that part has none by design
        nan = math.nan
        command_fields, truth_fields, link_event_rows = wire.command_fields, wire.truth_fields, wire.link_event_rows
        # ground truth for the digest, taken in at once (before a controller's record, which may
        # reduce what the digest holds, and at the end)
        t_rid, t_stamp, t_x, t_y, t_theta = truths = ([], [], [], [], [])
        truth_digest = self._digest if self._digest is not None and self._digest.ground_truth else None
        for route, log_t, pub_t, data, msg in items:
            if route is None:
                if self._part not in _SECOND:  # the other part counts them
                    self.undecodable += 1
                continue
            stats = route.stats
            stats[0] += 1
            if log_t > stats[2]:
                stats[2] = log_t
            if log_t < stats[1]:
                stats[1] = log_t
            kind = route.job
            if no_digest and kind != "other":
                self._digest_missed = True  # a run message before the configuration: digest() reads again
            try:
                if kind == "cmd":
                    seq, stamp, _, _ = command_fields(data)
                    route.account.on_command(seq, stamp)
                elif kind == "state":
                    tally = route.tally
                    tally.states += 1
                    tally.state_delays.add(log_t - pub_t)
                    if route.digest is not None:
                        route.digest.on_state(route.robot, stamp_of(data, nan))
                elif kind == "truth":
                    route.tally.truth += 1
                    if route.digest is not None and truth_digest is not None:
                        stamp, x, y, theta, _, _ = truth_fields(data)
                        t_rid.append(route.robot)
                        t_stamp.append(stamp)
                        t_x.append(x)
                        t_y.append(y)
                        t_theta.append(theta)
                elif kind == "link":
                    route.account.on_event_rows(link_event_rows(data))
                elif kind == "state_digest":  # a split read's parts: "state" in two halves
                    if route.digest is not None:
                        route.digest.on_state(route.robot, stamp_of(data, nan))
                elif kind == "state_tally":
                    tally = route.tally
                    tally.states += 1
                    tally.state_delays.add(log_t - pub_t)
                elif kind == "skip":
                    pass
                else:
                    if t_rid:
                        truth_digest.on_truths(*truths)
                        for column in truths:
                            column.clear()
                    route.handler(route, log_t, pub_t, data)
            except WireError:
                self.undecodable += 1
                continue
            if msg is not None and route.kept is not None:
                route.kept.append(msg)
        if t_rid:
            truth_digest.on_truths(*truths)

    # one handler per kind of the controller's channels (chosen once per channel)
    def _json(self, data: bytes) -> Any:
        # orjson first: a 100-robot tick's diagnostics record is 0.4 ms through json.loads, a
        # fifth of that through orjson; the standard library still reads what orjson refuses
        # (NaN tokens, integers past 64 bits) from logs written by other tools
        try:
            return orjson.loads(data)
        except orjson.JSONDecodeError:
            pass
        try:
            return json.loads(data)
        except ValueError:
            raise WireError("not JSON") from None

    def _diagnostics_fields(self, data: bytes) -> Any:
        """The fields of a diagnostics record that the digest and the lateness read, the others
        skipped unparsed (a 100-robot record is 46 kB of per-edge and per-robot lists: a third of
        the time of parsing it all); what the typed decoder refuses goes through :meth:`_json`."""
        try:
            fields = _DIAGNOSTICS_FIELDS(data)
        except msgspec.DecodeError:
            return self._json(data)
        return {name: getattr(fields, name) for name in _DiagnosticsFields.__struct_fields__}

    def _on_events(self, route: _Route, log_t: float, pub_t: float, data: bytes) -> None:
        obj = self._json(data)
        if self.keep_messages or (isinstance(obj, dict) and obj.get("event") == "stop"):
            self.events.append((log_t, obj))  # unkept: the stop events only
        if route.digest is not None and isinstance(obj, dict):
            route.digest.on_event(obj)

    def _on_diagnostics(self, route: _Route, log_t: float, pub_t: float, data: bytes) -> None:
        obj = self._json(data) if self.keep_messages else self._diagnostics_fields(data)
        if isinstance(obj, dict):
            late = obj.get("lateness_s")
            if _finite(late):
                self.lateness.append(late)
            if route.digest is not None:
                route.digest.on_diagnostics(obj)
        if self.keep_messages:
            self.diagnostics.append((log_t, obj))

    def _on_estop(self, route: _Route, log_t: float, pub_t: float, data: bytes) -> None:
        if route.digest is not None:
            route.digest.estop(data, log_t)

    def _on_other(self, route: _Route, log_t: float, pub_t: float, data: bytes) -> None:
        pass

    def _parse_config(self, data: bytes) -> None:
        try:
            text = data.decode()
            self.config = parse_config(yaml.safe_load(text), text, f"{self.path}:{CONFIG_ATTACHMENT}")
            self.config_error = None
        except ConfigError as exc:
            self.config_error = f"{CONFIG_ATTACHMENT} attachment: {exc}"
        except (yaml.YAMLError, UnicodeDecodeError) as exc:
            self.config_error = f"{CONFIG_ATTACHMENT} attachment is not valid YAML: {str(exc).splitlines()[0]}"
        if self.config is not None and self._digest is None and not self._digest_missed and self._part not in _SECOND:
            config = self.config
            self._digest = RunDigest(config.fleet_id, config.control, self.law(), config.runtime.max_state_age_s,
                                     keep_series=self.keep_messages, links=self.accounts,
                                     ground_truth=self.summarise)
            for route in self._by_topic.values():
                self._attach_digest(route)

    # -------------------------------------------------------------- overview

    @property
    def truncated(self) -> bool:
        return self.contents.truncated

    @property
    def error(self) -> str | None:
        return self.contents.error

    @property
    def message_count(self) -> int:
        """Messages read."""
        return sum(route.stats[0] for route in self._by_topic.values())

    @property
    def messages(self) -> list[LoggedMessage]:
        """The messages in file order (empty unless ``keep_messages``)."""
        return self.contents.messages

    def time_range(self) -> tuple[float, float] | None:
        """(first, last) message log time [s], or None for a log without messages."""
        routes = [r for r in self._by_topic.values() if r.stats[0]]
        if not routes:
            return None
        return min(r.stats[1] for r in routes), max(r.stats[2] for r in routes)

    def channel_counts(self) -> dict[str, tuple[int, float | None, float | None]]:
        """Per topic: (messages, first and last log time [s])."""
        return {topic: (r.stats[0], r.stats[1] if r.stats[0] else None, r.stats[2] if r.stats[0] else None)
                for topic, r in self._by_topic.items()}

    @property
    def config_name(self) -> str | None:
        return self.metadata.get("config_name") or (self.config.name if self.config else None)

    @property
    def software_version(self) -> str | None:
        return self.metadata.get("software_version")

    @property
    def mode(self) -> str:
        return self.metadata.get("mode") or "realtime"

    def require_config(self) -> FleetConfig:
        if self.config is None:
            raise LogFileError(f"{self.path}: {self.config_error}")
        return self.config

    # -------------------------------------------------------------- the run

    def law(self) -> str:
        """The law that ran: the ``fleet`` metadata's ``law``, else the configuration's
        (the rule of :func:`fleet.run.realtime.summary_from_log`)."""
        meta = _unquote(self.metadata.get("law"))
        if meta:
            return meta
        return self.require_config().controller.law

    def tick_times(self) -> np.ndarray:
        """Wall times [s] of the control ticks (kept messages): diagnostics records if any, else
        command log times (the controller publishes one command per robot per tick)."""
        if self.diagnostics:
            return np.array([t for t, _ in self.diagnostics], float)
        for streams in self.robots.values():
            if streams.cmd:
                return np.array([m.log_time_s for m in streams.cmd], float)
        return np.empty(0)

    def stop_event(self) -> dict:
        """The last ``stop`` event of /controller/events ({} if the run was cut short)."""
        return next((ev for _, ev in reversed(self.events)
                     if isinstance(ev, dict) and ev.get("event") == "stop"), {})

    def digest(self, ground_truth: bool = True) -> RunDigest:
        """The log's records through :class:`fleet.log.digest.RunDigest` (what the run's own
        summary came from), fed during the read. A log whose configuration came after its first
        messages is read a second time for it, as is one read without summarising when
        ``ground_truth`` (the summary) is asked for."""
        if (self._digest is None or self._digest_missed
                or (ground_truth and not self._digest.ground_truth)):
            config = self.require_config()
            if self.keep_messages or not self.path.name:
                again = FleetLog(LogContents(self.path, self.contents.profile, self.contents.library,
                                             dict(self.contents.channels), [],
                                             {CONFIG_ATTACHMENT: self.contents.attachments[CONFIG_ATTACHMENT]},
                                             dict(self.contents.metadata)), keep_messages=False)
                again._handle_many([(again._route_for(msg.topic, msg.encoding), msg.log_time_s,
                                     msg.publish_time_s, msg.data, None) for msg in self.contents.messages])
            else:
                again = _scan(self.path, None, keep_messages=False)
            if again._digest is None:
                raise LogFileError(f"{self.path}: cannot digest the run of {config.name}")
            self._digest, self._digest_missed = again._digest, False
        return self._digest

    def window(self) -> RunWindow:
        """t0, t_end, law and compute_s of the run (see :class:`RunWindow`).

        The run's own rule (:meth:`fleet.log.digest.RunDigest.window`): t0 of the ``start``
        event, t_end of the ``stop`` event, or for a log cut short the end of the last tick's
        period; compute_s is the ``stop`` event's ``loop_s`` (else t_end - t0). A log without a
        ``start`` event falls back to its tick times (diagnostics, else commands).
        """
        try:
            t0, t_end = self.digest(ground_truth=False).window()
            source = "events"
        except ValueError:
            ticks = self.tick_times()
            if ticks.size == 0:
                raise LogFileError(f"{self.path}: no run recorded (no start event, no control ticks)") from None
            t0, t_end = float(ticks[0]), float(ticks[-1])
            source = "diagnostics" if self.diagnostics else "commands"
        loop_s = self.stop_event().get("loop_s")
        compute = float(loop_s) if _finite(loop_s) and loop_s else t_end - t0
        return RunWindow(t0, t_end, self.law(), compute, source)

    def truth_samples(self) -> dict[int, list[tuple[float, float, float, float]]]:
        """Per robot (t, x, y, theta): the ground truth at each report, t = the report stamp [s] (kept messages)."""
        return {rid: wire.truth_rows(msg.data for msg in streams.truth) for rid, streams in self.robots.items()}

    def trajectory(self, window: RunWindow | None = None) -> Trajectory:
        """The ground-truth trajectory over the run, t = 0 at the run's t0 (kept messages)."""
        config = self.require_config()
        window = window or self.window()
        try:
            return truth_trajectory(config.robot_ids, self.truth_samples(), window.t0, window.t_end)
        except ValueError as exc:
            raise LogFileError(f"{self.path}: {exc}") from None

    def summary(self) -> dict:
        """``summary.json`` (CONTRACTS section 4) from the log alone: the digest's, as the run
        computed its own (so the two agree)."""
        config = self.require_config()
        try:
            return self.digest().summary(config.name, self.mode)
        except (ValueError, KeyError, TypeError) as exc:
            raise LogFileError(f"{self.path}: {exc}") from None

    # -------------------------------------------------------------- per-robot series

    def commands(self, robot_id: int) -> dict[str, np.ndarray]:
        """Arrays of robot_id's commands (kept messages): seq, stamp [s], log_time [s], v [m/s], w [rad/s]."""
        rows = []
        for msg in self.robots[robot_id].cmd:
            try:
                c = wire.decode_command(msg.data)
            except WireError:
                continue
            rows.append((c.seq, c.stamp, msg.log_time_s, c.v, c.w))
        arr = np.array(rows, float).reshape(-1, 5)
        return {"seq": arr[:, 0].astype(np.int64), "stamp": arr[:, 1], "log_time": arr[:, 2],
                "v": arr[:, 3], "w": arr[:, 4]}

    def link_events(self, robot_id: int) -> list[dict[str, Any]]:
        """Every link event of robot_id's batches, in batch order (kept messages)."""
        return wire.link_events(msg.data for msg in self.robots[robot_id].link)


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _unquote(value: str | None) -> str | None:
    """Metadata values that are not strings are stored as JSON; undo that for strings."""
    if value is None:
        return None
    if value.startswith('"'):
        try:
            return json.loads(value)
        except ValueError:
            return value
    return value


def summary_from_log(source: str | os.PathLike[str] | LogContents) -> dict:
    """``summary.json`` of a recorded run (a path, read in one streaming pass, or what
    :func:`read_messages` returned).

    Raises
    ------
    LogFileError
        Not an MCAP log, no configuration attached, no run recorded, or no ground truth.
    """
    log = FleetLog(source) if isinstance(source, LogContents) else read_log(source, keep_messages=False)
    return log.summary()


def _scan(path: Path, progress: Callable[[int], None] | None, keep_messages: bool, summarise: bool = True,
          part: str | None = None, limit: int | None = None) -> FleetLog:
    log = FleetLog(path=path, keep_messages=keep_messages, summarise=summarise, part=part)
    # A read allocates a few dicts per message and frees them at once: no reference cycles to
    # find, so the cyclic collector's passes over the growing heap are pure cost (10-20 %).
    collecting = gc.isenabled()
    gc.disable()
    try:
        result = scan_mcap(path, log, progress, limit=limit)
    except OSError as exc:
        raise LogFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    finally:
        if collecting:
            gc.enable()
    log.contents.truncated = not result.complete
    log.contents.error = result.error
    log.scan_result = result
    log.robots = dict(sorted(log.robots.items()))
    return log


@dataclass
class _LinksPart:
    """What the second part of a split read hands back: the robots' link accounts and (if it
    kept them) states' tallies, the payloads it could not decode, and how its scan ended."""

    accounts: dict[int, LinkAccount]
    tallies: dict[int, _RobotTally]
    undecodable: int
    scan: ScanResult


def _read_links(path: Path, limit: int, part: str) -> _LinksPart:
    log = _scan(path, None, keep_messages=False, summarise=False, part=part, limit=limit)
    tallies = log.tallies if _PARTS[part].get("state") == "state_tally" else {}
    return _LinksPart(log.accounts, tallies, log.undecodable, log.scan_result)


#: The second process of a split read: this module imported by name (run as ``-m`` its classes
#: would pickle as ``__main__``'s, which the reader's process does not have), from where the
#: reader's process has it (its first argument); a failure is the reader's to handle, silently.
_LINKS_PART_MAIN = """import sys
sys.path.insert(0, sys.argv.pop(1))
try:
    from fleet.log.reader import links_part_main
except Exception:
    sys.exit(1)
sys.exit(links_part_main())"""


_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])  # the folder that holds fleet/


def links_part_main(argv: list[str] | None = None) -> int:
    """The second process of a split read (arguments PATH LIMIT PART): reads its part
    (``"links"`` or ``"links+tally"``) and writes it, pickled, to standard output."""
    # the reader's process takes Ctrl-C (one line) and ends this one, which would print a trace
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    path, limit, which = argv if argv is not None else sys.argv[1:]
    try:
        part = _read_links(Path(path), int(limit), which)
    except Exception:  # the reader's process reads the part itself, and says what is wrong
        return 1
    sys.stdout.buffer.write(pickle.dumps(part, protocol=pickle.HIGHEST_PROTOCOL))
    sys.stdout.buffer.flush()
    return 0


def _split_read(path: Path, progress: Callable[[int], None] | None, summarise: bool) -> FleetLog:
    """:func:`read_log` on two cores: the link accounting in a second process (a third of the
    read of a 100-robot log), the rest here, both scans up to the size the file had at the start
    (a log still being written reads the same records in both); the parts' results are
    combined. If the second process fails or read otherwise, its part is read here."""
    limit = path.stat().st_size
    second, first = _SPLITS[bool(summarise)]
    # a process of its own (not multiprocessing's, which imports the caller's main module again)
    helper = subprocess.Popen([sys.executable, "-c", _LINKS_PART_MAIN, _PACKAGE_ROOT, str(path), str(limit), second],
                              stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                              process_group=0)  # a Ctrl-C at the terminal is this process's to handle
    part: _LinksPart | None = None
    try:
        log = _scan(path, progress, keep_messages=False, summarise=summarise, part=first, limit=limit)
        try:
            part = pickle.loads(helper.stdout.read())
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError):
            part = None  # it failed: its part is read here, which raises what is wrong
    finally:
        helper.stdout.close()
        if part is None:  # failed, or this read was interrupted: not waited for
            helper.kill()
        helper.wait()
    if not isinstance(part, _LinksPart) or part.scan != log.scan_result:
        part = _read_links(path, limit, second)
    log._adopt_links(part)
    return log


def read_log(path: str | os.PathLike[str], progress: Callable[[int], None] | None = None,
             keep_messages: bool = True, summarise: bool = True, workers: int = 1) -> FleetLog:
    """Read a fleet log as far as it goes, in one pass.

    ``keep_messages=False`` keeps only what ``info`` and ``summary`` need: memory independent
    of the log's length. ``summarise=False`` leaves out the ground truth's alignment and
    reduction, which only the summary needs (``info``: a fifth of the read); asked for the
    summary later, such a log is read again.

    ``workers=2`` (with ``keep_messages=False``) reads on two cores: the link accounting in a
    second process. The result is the same as one process's.

    Raises
    ------
    LogFileError
        Missing, unreadable or not an MCAP file.
    """
    path = check_mcap(path)
    if workers > 1 and not keep_messages:
        try:
            return _split_read(path, progress, summarise)
        except OSError as exc:
            raise LogFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return _scan(path, progress, keep_messages, summarise)


# ---------------------------------------------------------------------- statistics


def channel_stats(log: FleetLog) -> list[dict[str, Any]]:
    """Per channel: topic, encoding, schema, count, first/last log time [s], rate [Hz]."""
    counts = log.channel_counts()
    out = []
    for topic, ch in log.contents.channels.items():
        n, first, last = counts.get(topic, (0, None, None))
        span = (last - first) if n > 1 else 0.0
        out.append({
            "topic": topic,
            "encoding": ch.message_encoding,
            "schema": ch.schema_name,
            "count": n,
            "first_s": first,
            "last_s": last,
            "rate_hz": (n - 1) / span if span > 0 else None,
        })
    return out


@dataclass
class LinkStats:
    """Link statistics of one robot, measured from the log's timestamps.

    Command counts: ``sent`` (cmd messages the controller published), ``seen`` (distinct seqs
    the agent received: delivered to its link model, dropped by it or rejected), ``dropped``
    (lost on the emulated downlink), ``delivered`` (distinct seqs the link delivered, the one
    definition of :mod:`fleet.log.accounting`),
    ``executed``, ``stale`` (older than the one executing), ``duplicate``, ``reordered``
    (delivered after a newer seq), ``rejected``, ``watchdog`` stops, ``estop``.
    Fractions are of ``sent``. Delays [s]: ``delay`` = agent delivery time - command stamp (the
    whole path: Zenoh and the emulated link), ``link_delay`` = the emulated one-way delays drawn.
    Uplink: ``states_reported`` (reports the firmware produced), ``states_dropped`` (lost on the
    emulated uplink), ``states_received`` (state messages logged at the controller), and
    ``state_delay`` = controller receive time - report stamp.
    """

    robot_id: int
    sent: int = 0
    seen: int = 0
    dropped: int = 0
    delivered: int = 0
    executed: int = 0
    stale: int = 0
    duplicate: int = 0
    reordered: int = 0
    rejected: int = 0
    watchdog: int = 0
    estop: int = 0
    states_reported: int = 0
    states_dropped: int = 0
    states_received: int = 0
    truth_samples: int = 0
    delay: dict[str, float | None] = field(default_factory=dict)
    link_delay: dict[str, float | None] = field(default_factory=dict)
    state_delay: dict[str, float | None] = field(default_factory=dict)
    # series for the timeline figure: (send time, delay) of delivered commands, drop times
    delivered_series: np.ndarray = field(default_factory=lambda: np.empty((0, 2)), repr=False)
    dropped_times: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    stale_times: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    watchdog_times: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)

    @property
    def delivered_fraction(self) -> float | None:
        return self.delivered / self.sent if self.sent else None

    @property
    def dropped_fraction(self) -> float | None:
        return self.dropped / self.sent if self.sent else None

    @property
    def unseen(self) -> int:
        """Commands sent that the agent never reported (lost in transport or in flight at the end)."""
        return max(self.sent - self.seen, 0)

    def as_dict(self) -> dict[str, Any]:
        return {
            "robot": self.robot_id,
            "commands": {
                "sent": self.sent, "seen_by_agent": self.seen, "unseen": self.unseen,
                "dropped": self.dropped, "delivered": self.delivered, "executed": self.executed,
                "stale": self.stale, "duplicate": self.duplicate, "reordered": self.reordered,
                "rejected": self.rejected,
                "delivered_fraction": self.delivered_fraction, "dropped_fraction": self.dropped_fraction,
            },
            "delay_s": self.delay,
            "link_delay_s": self.link_delay,
            "watchdog_stops": self.watchdog,
            "estops": self.estop,
            "states": {"reported": self.states_reported, "dropped": self.states_dropped,
                       "received": self.states_received},
            "state_delay_s": self.state_delay,
            "truth_samples": self.truth_samples,
        }


def link_stats(log: FleetLog) -> dict[int, LinkStats]:
    """Per robot link statistics (see :class:`LinkStats`), from the link accounts the read fed
    (:class:`fleet.log.accounting.LinkAccount`); the timelines only when messages were kept."""
    out: dict[int, LinkStats] = {}
    for rid in log.robots:
        account = log.accounts.get(rid) or LinkAccount(rid)
        tally = log.tallies.get(rid) or _RobotTally()
        kinds = account.kinds
        st = LinkStats(rid)
        st.sent, st.seen, st.dropped, st.delivered = account.sent, account.seen, account.dropped, account.delivered
        st.rejected, st.reordered = account.rejected, account.reordered
        st.executed, st.stale, st.duplicate = (kinds.get(k, 0) for k in ("executed", "stale", "duplicate"))
        st.watchdog, st.estop = kinds.get("watchdog", 0), kinds.get("estop", 0)
        st.states_reported, st.states_dropped = account.states_reported, kinds.get("state_dropped", 0)
        st.states_received, st.truth_samples = tally.states, tally.truth
        st.delay = account.delivery_delays.distribution()
        st.link_delay = account.link_delays.distribution()
        st.state_delay = tally.state_delays.distribution()
        st.delivered_series = np.array(sorted(account.delivered_series), float).reshape(-1, 2)
        st.dropped_times = np.array(account.event_times["dropped"], float)
        st.stale_times = np.array(account.event_times["stale"], float)
        st.watchdog_times = np.array(account.event_times["watchdog"], float)
        out[rid] = st
    return out


def lateness_series(log: FleetLog) -> tuple[np.ndarray, np.ndarray]:
    """(tick wall times [s], lateness [s]) from the diagnostics (empty if none recorded)."""
    rows = [(t, d["lateness_s"]) for t, d in log.diagnostics
            if isinstance(d, dict) and _finite(d.get("lateness_s"))]
    arr = np.array(rows, float).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


# ---------------------------------------------------------------------- export


#: Foxglove's well-known ``foxglove.PoseInFrame`` as a JSON Schema.
POSE_IN_FRAME_SCHEMA: dict[str, Any] = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object", "title": "time", "description": "Timestamp of pose",
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
        },
        "frame_id": {"type": "string", "description": "Frame of reference for pose position and orientation"},
        "pose": {
            "title": "foxglove.Pose", "description": "Pose in 3D space", "type": "object",
            "properties": {
                "position": {"title": "foxglove.Vector3", "type": "object",
                             "description": "Point denoting position in 3D space",
                             "properties": {k: {"type": "number"} for k in ("x", "y", "z")}},
                "orientation": {"title": "foxglove.Quaternion", "type": "object",
                                "description": "Quaternion denoting orientation in 3D space",
                                "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")}},
            },
        },
    },
}
POSE_FRAME = "world"


def quaternion_from_yaw(theta: float) -> dict[str, float]:
    """Rotation by theta [rad] about +z as a unit quaternion {x, y, z, w}."""
    return {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * theta), "w": math.cos(0.5 * theta)}


def _stamp(t: float) -> dict[str, int]:
    ns = max(int(round(t * 1e9)), 0)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def pose_in_frame(t: float, x: float, y: float, theta: float) -> dict[str, Any]:
    """A ``foxglove.PoseInFrame`` message at time t [s] for a planar pose."""
    return {"timestamp": _stamp(t), "frame_id": POSE_FRAME,
            "pose": {"position": {"x": x, "y": y, "z": 0.0}, "orientation": quaternion_from_yaw(theta)}}


def _json_bytes(obj: Any) -> bytes:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_json_default).encode()
    except ValueError:  # a non-finite float: null, as strict JSON readers (Foxglove) need
        return json.dumps(json_ready(obj), separators=(",", ":"), default=_json_default).encode()


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return bytes(obj).hex()
    return str(obj)


def _unpack(data: bytes) -> Any:
    return msgpack.unpackb(data, raw=False, strict_map_key=False)


def export_json_mcap(log: FleetLog, out: str | os.PathLike[str],
                     progress: Callable[[int], None] | None = None) -> dict[str, int]:
    """Write ``log`` to ``out`` as an MCAP whose every channel is JSON (openable by Foxglove).

    msgpack channels are re-encoded as JSON with their JSON Schemas; JSON channels are copied;
    attachments and metadata are copied. Each robot's poses are added in Foxglove's
    ``foxglove.PoseInFrame``: ``/robot/{id}/pose`` (ground truth) and ``/robot/{id}/odom``
    (the odometric pose reported to the controller). Returns messages written per topic.

    Raises
    ------
    OSError
        ``out`` cannot be written.
    """
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    counts: Counter[str] = Counter()
    with open(path, "wb") as f:
        writer = McapWriter(f)
        writer.start(log.contents.profile or "fleet", library=log.contents.library or "fleet-log export")
        for name, record in log.contents.metadata.items():
            writer.add_metadata(name, dict(record))
        writer.add_metadata("fleet-log export", {"source": str(log.path),
                                                 "truncated_source": json.dumps(log.truncated)})
        for name, (media_type, data) in log.contents.attachments.items():
            writer.add_attachment(create_time=0, log_time=0, name=name, media_type=media_type, data=data)
        channel_ids: dict[str, int] = {}
        schema_ids: dict[str, int] = {}

        def schema_id(name: str, schema: Any) -> int:
            if schema is None:
                return 0
            data = json.dumps(schema, sort_keys=True)
            key = name + "\0" + data
            if key not in schema_ids:
                schema_ids[key] = writer.register_schema(name, SCHEMA_ENCODING_JSONSCHEMA, data.encode())
            return schema_ids[key]

        for topic, ch in log.contents.channels.items():
            schema = ch.schema if ch.schema_encoding == SCHEMA_ENCODING_JSONSCHEMA else None
            channel_ids[topic] = writer.register_channel(topic, ENCODING_JSON, schema_id(ch.schema_name, schema))
        pose_schema = schema_id(POSE_IN_FRAME_SCHEMA["title"], POSE_IN_FRAME_SCHEMA)
        pose_channels: dict[tuple[int, str], int] = {}

        def pose_channel(rid: int, leaf: str) -> int:
            key = (rid, leaf)
            if key not in pose_channels:
                pose_channels[key] = writer.register_channel(f"/robot/{rid}/{leaf}", ENCODING_JSON, pose_schema)
            return pose_channels[key]

        for n, msg in enumerate(log.messages):
            if progress is not None and n % 4096 == 0:
                progress(n)
            log_ns, pub_ns = int(round(msg.log_time_s * 1e9)), int(round(msg.publish_time_s * 1e9))
            if msg.encoding == ENCODING_MSGPACK:
                try:
                    obj = _unpack(msg.data)
                except Exception:
                    counts["(undecodable)"] += 1
                    continue
                data = _json_bytes(obj)
            elif msg.encoding == ENCODING_JSON:
                data, obj = msg.data, None
            else:
                counts["(unsupported encoding)"] += 1
                continue
            writer.add_message(channel_ids[msg.topic], log_time=log_ns, publish_time=pub_ns,
                               data=data, sequence=msg.sequence)
            counts[msg.topic] += 1
            parsed = parse_robot_topic(msg.topic)
            if parsed is not None and parsed[2] in ("truth", "state") and isinstance(obj, dict):
                try:
                    pose = (float(obj["stamp"]), float(obj["x"]), float(obj["y"]), float(obj["theta"]))
                except (KeyError, TypeError, ValueError):
                    continue
                if not all(math.isfinite(v) for v in pose):
                    continue
                leaf = "pose" if parsed[2] == "truth" else "odom"
                rid = parsed[1]
                writer.add_message(pose_channel(rid, leaf), log_time=log_ns, publish_time=pub_ns,
                                   data=_json_bytes(pose_in_frame(*pose)))
                counts[f"/robot/{rid}/{leaf}"] += 1
        writer.finish()
    return dict(counts)


def _flatten(obj: Any, prefix: str, out: dict[str, Any]) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(obj, (list, tuple)):
        out[prefix or "value"] = json.dumps(json_ready(list(obj)), default=_json_default)
    elif isinstance(obj, bool):
        out[prefix or "value"] = "true" if obj else "false"
    elif obj is None:
        out[prefix or "value"] = ""
    elif isinstance(obj, float):
        out[prefix or "value"] = repr(obj)
    elif isinstance(obj, (bytes, bytearray)):
        out[prefix or "value"] = bytes(obj).hex()
    else:
        out[prefix or "value"] = obj


def csv_name(topic: str) -> str:
    """File name of a topic's CSV: ``fleet/lab/robot/1/cmd`` -> ``fleet.lab.robot.1.cmd.csv``."""
    name = re.sub(r"[^A-Za-z0-9_.-]+", ".", topic.strip("/")).strip(".")
    return (name or "topic") + ".csv"


def export_csv(log: FleetLog, out_dir: str | os.PathLike[str],
               progress: Callable[[int], None] | None = None) -> list[Path]:
    """One CSV per channel in ``out_dir`` (maps flattened with dotted keys, lists as JSON strings).

    Columns: ``log_time_s``, ``publish_time_s``, ``sequence``, then the payload's fields in
    first-seen order. Also ``link_events.csv`` (one row per link event, every robot) and the
    attachments as files. Returns the files written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    columns: dict[str, dict[str, None]] = defaultdict(dict)
    event_rows: list[dict[str, Any]] = []
    event_cols: dict[str, None] = {"robot": None, "batch_stamp": None}
    for n, msg in enumerate(log.messages):
        if progress is not None and n % 4096 == 0:
            progress(n)
        try:
            obj = msg.decode()
        except Exception:
            continue
        row: dict[str, Any] = {"log_time_s": repr(msg.log_time_s), "publish_time_s": repr(msg.publish_time_s),
                               "sequence": msg.sequence}
        _flatten(obj, "", row)
        cols = columns[msg.topic]
        for k in row:
            cols.setdefault(k, None)
        rows[msg.topic].append(row)
        parsed = parse_robot_topic(msg.topic)
        if parsed is not None and parsed[2] == "link" and isinstance(obj, dict):
            for ev in obj.get("events") or ():
                if isinstance(ev, dict):
                    er: dict[str, Any] = {"robot": obj.get("robot"), "batch_stamp": repr(obj.get("stamp"))}
                    _flatten(ev, "", er)
                    for k in er:
                        event_cols.setdefault(k, None)
                    event_rows.append(er)
    written = []
    for topic in log.contents.channels:
        written.append(_write_csv(out / csv_name(topic), list(columns.get(topic) or
                                                              {"log_time_s": 0, "publish_time_s": 0, "sequence": 0}),
                                  rows.get(topic, [])))
    if event_rows or any(s.link for s in log.robots.values()):
        written.append(_write_csv(out / "link_events.csv", list(event_cols), event_rows))
    for name, (_, data) in log.contents.attachments.items():
        target = out / re.sub(r"[^A-Za-z0-9_.-]+", "_", name)
        target.write_bytes(data)
        written.append(target)
    return written


def _write_csv(path: Path, cols: list[str], rows: Iterable[dict[str, Any]]) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, restval="", extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return path


def info_dict(log: FleetLog, file_size: int | None = None) -> dict[str, Any]:
    """Everything ``fleet-log info`` shows, as JSON-ready data."""
    tr = log.time_range()
    stats = link_stats(log)
    out: dict[str, Any] = {
        "file": str(log.path),
        "size_bytes": file_size,
        "profile": log.contents.profile,
        "library": log.contents.library,
        "truncated": log.truncated,
        "truncation": log.error if log.truncated else None,
        "config_name": log.config_name,
        "software_version": log.software_version,
        "mode": log.mode,
        "fleet_id": log.fleet_id,
        "metadata": log.metadata,
        "start_time_s": tr[0] if tr else None,
        "end_time_s": tr[1] if tr else None,
        "duration_s": (tr[1] - tr[0]) if tr else 0.0,
        "messages": log.message_count,
        "channels": channel_stats(log),
        "attachments": {name: {"media_type": mt, "size_bytes": log.attachment_sizes.get(name, len(data))}
                        for name, (mt, data) in log.contents.attachments.items()},
        "has_summary": log.recorded_summary is not None,
        "config_error": log.config_error,
        "robots": {str(rid): s.as_dict() for rid, s in stats.items()},
    }
    try:
        window = log.window()
        out["run"] = {"t0": window.t0, "t_end": window.t_end, "duration_s": window.t_end - window.t0,
                      "law": window.law, "compute_s": window.compute_s, "source": window.source}
    except (LogFileError, ConfigError):
        out["run"] = None
    out["tick_lateness_s"] = distribution(log.lateness) if len(log.lateness) else None
    return json_ready(out)
