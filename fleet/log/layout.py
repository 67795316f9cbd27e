"""The run log's layout, in one place (in the spirit of mcap's ``well_known``): topics, schemas,
encodings, attachments and metadata of every MCAP file this project writes.

Every writer (the real-time controller, virtual-time runs with ``--out``, synthetic logs) and
every reader (``fleet-log``, ``fleet-stress``, the summary from a log) takes its names from here.
Importing it loads neither Zenoh nor the runners.

=====================================  ========  =============================================
topic                                  encoding  content (log time / publish time)
=====================================  ========  =============================================
``fleet/{fleet}/robot/{id}/cmd``       msgpack   every command exactly as sent (time just
                                                 before the publisher's put / its stamp)
``fleet/{fleet}/robot/{id}/state``     msgpack   every state received (receive time / stamp)
``fleet/{fleet}/robot/{id}/link``      msgpack   the agent's link/firmware event batches
                                                 (receive time / batch stamp)
``fleet/{fleet}/robot/{id}/truth``     msgpack   ground truth at the report cycle
                                                 (receive time / report time)
``fleet/{fleet}/estop``                msgpack   e-stops sent by the controller
``/controller/diagnostics``            json      one record per tick (:data:`DIAGNOSTICS_SCHEMA`)
``/controller/events``                 json      run events (:data:`EVENT_SCHEMA`)
=====================================  ========  =============================================

Attachments: ``config.yaml`` (the configuration text) and, for a finished run, ``summary.json``.
Metadata record ``fleet``: software version, start time, ``mode`` (``realtime`` or ``sampled``),
``law``, ``config_name``, ``fleet_id``, ``rate_hz``, ``duration_s``.

Times are seconds in the API and nanoseconds in the file; in real time they are wall-clock
seconds (``time.time()``), the clock the agents stamp with.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import msgpack
import msgspec

from fleet.errors import ConfigError
from fleet.net import wire

__all__ = [
    "PROFILE", "METADATA_NAME", "CONFIG_ATTACHMENT", "CONFIG_MEDIA_TYPE", "SUMMARY_ATTACHMENT",
    "ENCODING_MSGPACK", "ENCODING_JSON", "SCHEMA_ENCODING_JSONSCHEMA", "MCAP_MAGIC",
    "DIAGNOSTICS_TOPIC", "EVENTS_TOPIC",
    "CMD_SCHEMA", "STATE_SCHEMA", "TRUTH_SCHEMA", "LINK_EVENT_SCHEMA", "LINK_BATCH_SCHEMA",
    "ESTOP_SCHEMA", "DIAGNOSTICS_SCHEMA", "EVENT_SCHEMA", "ROBOT_LEAVES",
    "Channel", "run_channels", "robot_topic", "parse_robot_topic", "stamp_of", "resolve_log_path", "summary_path_for",
]

#: MCAP profile of every fleet log.
PROFILE = "fleet"
#: Name of the metadata record written at the start of a log.
METADATA_NAME = "fleet"
#: Attachment name and media type of the configuration text.
CONFIG_ATTACHMENT = "config.yaml"
CONFIG_MEDIA_TYPE = "application/yaml"
#: Attachment of a finished run's summary (CONTRACTS.md section 4).
SUMMARY_ATTACHMENT = "summary.json"

ENCODING_MSGPACK = "msgpack"
ENCODING_JSON = "json"
SCHEMA_ENCODING_JSONSCHEMA = "jsonschema"
#: The first bytes of every MCAP file.
MCAP_MAGIC = b"\x89MCAP0\r\n"

DIAGNOSTICS_TOPIC = "/controller/diagnostics"
EVENTS_TOPIC = "/controller/events"

_DRAFT = "https://json-schema.org/draft/2020-12/schema"

# ------------------------------------------------------------------ wire messages (msgpack)

CMD_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT,
    "title": "fleet.Command",
    "description": "Velocity command, controller -> agent (msgpack map).",
    "type": "object",
    "properties": {
        "seq": {"type": "integer", "minimum": 0, "description": "per-robot sequence, +1 per command"},
        "stamp": {"type": "number", "description": "send time, sender clock [s]"},
        "v": {"type": "number", "description": "translational velocity [m/s]"},
        "w": {"type": "number", "description": "rotational velocity [rad/s]"},
        "ctl": {"type": "string", "description": "the sending controller's id (Zenoh session id); absent: "
                                               "an anonymous controller"},
    },
    "required": ["seq", "stamp", "v", "w"],
}

STATE_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT,
    "title": "fleet.State",
    "description": "Firmware state report, agent -> controller (msgpack map).",
    "type": "object",
    "properties": {
        "seq": {"type": "integer", "minimum": 0, "description": "per-robot report number"},
        "stamp": {"type": "number", "description": "report time, agent clock [s]"},
        "x": {"type": "number", "description": "odometric x, world frame [m]"},
        "y": {"type": "number", "description": "odometric y, world frame [m]"},
        "theta": {"type": "number", "description": "odometric heading [rad], (-pi, pi]"},
        "v": {"type": "number", "description": "executed translational velocity [m/s]"},
        "w": {"type": "number", "description": "executed rotational velocity [rad/s]"},
        "cmd_seq": {"type": "integer", "minimum": -1, "description": "command executed, -1 none"},
        "stopped": {"type": "boolean", "description": "watchdog or e-stop holds the robot"},
        "ctl": {"type": ["string", "null"], "description": "the controller the agent obeys; null: none yet, "
                                                          "released, or anonymous"},
    },
    "required": ["seq", "stamp", "x", "y", "theta", "v", "w", "cmd_seq", "stopped"],
}

TRUTH_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT,
    "title": "fleet.Truth",
    "description": "Ground truth at a report time (never passes the link model).",
    "type": "object",
    "properties": {
        "stamp": {"type": "number", "description": "report time [s]"},
        "x": {"type": "number", "description": "true x, world frame [m]"},
        "y": {"type": "number", "description": "true y, world frame [m]"},
        "theta": {"type": "number", "description": "true heading [rad], (-pi, pi]"},
        "v": {"type": "number", "description": "executed translational velocity [m/s]"},
        "w": {"type": "number", "description": "executed rotational velocity [rad/s]"},
    },
    "required": ["stamp", "x", "y", "theta", "v", "w"],
}

LINK_EVENT_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT,
    "title": "fleet.LinkEvent",
    "description": "One link or firmware event of an agent.",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "event time, agent clock [s]"},
        "event": {"type": "string", "enum": list(wire.LINK_EVENTS)},
        "seq": {"type": "integer", "minimum": -1,
                "description": "command seq (state seq for state_* events), -1 if unknown"},
        "delay": {"type": "number", "minimum": 0, "description": "one-way delay drawn [s]"},
        "reason": {"type": "string", "description": "why a payload was rejected; why a latch was released "
                                                   "(watchdog, gone)"},
        "ctl": {"type": ["string", "null"], "description": "foreign: the controller that sent the command; "
                                                          "released: the controller let go of"},
    },
    "required": ["t", "event", "seq"],
}

LINK_BATCH_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT,
    "title": "fleet.LinkBatch",
    "description": "The events of one agent since its previous batch, one batch per report cycle.",
    "type": "object",
    "properties": {
        "robot": {"type": "integer", "minimum": 0},
        "stamp": {"type": "number", "description": "report time the batch was cut [s]"},
        "events": {"type": "array", "items": {k: v for k, v in LINK_EVENT_SCHEMA.items() if k != "$schema"}},
    },
    "required": ["robot", "stamp", "events"],
}

ESTOP_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT,
    "title": "fleet.Estop",
    "description": "Emergency stop of every agent of the fleet (msgpack map). Agents act on any "
                   "payload on the key; the controller sends these fields.",
    "type": "object",
    "properties": {
        "stamp": {"type": "number", "description": "send time, sender clock [s]"},
        "reason": {"type": "string", "description": "why the fleet was stopped"},
    },
}

# ------------------------------------------------------------------ controller records (json)

_ARR = {"type": "array"}
_NUMS = {"type": "array", "items": {"type": ["number", "null"]}}
_BOOLS = {"type": "array", "items": {"type": "boolean"}}

DIAGNOSTICS_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT,
    "title": "fleet.ControllerDiagnostics",
    "description": "One control tick. Per-edge arrays follow formation.edges, per-robot arrays "
                   "the robots list; null stands for a non-finite value.",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "tick time, run clock [s]"},
        "t_run": {"type": "number", "description": "controller time t - t0 [s]"},
        "tick": {"type": "integer", "description": "schedule index k (t_k = t0 + k / rate_hz)"},
        "lateness_s": {"type": "number", "description": "tick start - t_k [s]"},
        "missed": {"type": "integer", "description": "ticks skipped so far (> 1 period late)"},
        "compute_s": {"type": "number", "description": "law, limits and encoding [s]"},
        "distance_errors": {**_NUMS, "description": "e_ij from reported poses [m]"},
        "alpha_upper": {**_NUMS, "description": "prescribed bound alpha-bar(t) of eq. (20) [m]"},
        "alpha_lower": {**_NUMS, "description": "prescribed bound alpha-underline(t) [m]: e > -alpha_lower"},
        "z": {**_NUMS, "description": "eta/beta per edge"},
        "sigma": {**_NUMS, "description": "barrier transform per edge"},
        "theta_error": {**_NUMS, "description": "theta_i - theta_id [rad]"},
        "theta_bound": {**_NUMS, "description": "theta_max * beta_theta(t) [rad] (null: the law has no "
                                                "angle envelope, the baseline of eq. 60)"},
        "edge_margin": {**_NUMS, "description": "normalised distance to the edge bounds (0 on a bound)"},
        "angle_margin": {**_NUMS, "description": "normalised distance to the angle bound"},
        "state_ages": {**_NUMS, "description": "time since each robot's newest state [s]"},
        "cmd_lag": {**_ARR, "items": {"type": "integer"},
                    "description": "commands sent to each robot but not yet in its reported cmd_seq"},
        "v": {**_NUMS, "description": "commanded v after limits [m/s]"},
        "w": {**_NUMS, "description": "commanded w after limits [rad/s]"},
        "saturated": {**_BOOLS, "description": "a limit clipped v or w"},
        "edge_breach": {**_BOOLS, "description": "edge outside its prescribed bounds"},
        "angle_breach": {**_BOOLS, "description": "angle error outside its prescribed bound"},
        "lost": {**_ARR, "items": {"type": "integer"}, "description": "robots whose agent is lost"},
        "stale_edges": {**_BOOLS, "description": "edge touches a lost robot or one not following"},
        "not_following": {**_ARR, "items": {"type": "integer"},
                          "description": "robots not following at this tick: newest state older than "
                                         "runtime.max_state_age_s, or reporting another controller"},
        "foreign_ctl": {"type": "object", "additionalProperties": {"type": "string"},
                        "description": "robot id -> the other controller (ctl) its newest state reports"},
        "rigidity_eig": {"type": ["number", "null"],
                         "description": "lambda_min(R R^T) of the poses the law ran on [m^2] (Lemma 3: 0 when "
                                        "the framework loses infinitesimal rigidity); null when not computed "
                                        "(a formation above 64 edges: every ceil(edges/64)-th tick)"},
        "horizon_s": {**_NUMS, "description": "latency compensation: prediction span from each report's stamp "
                                            "[s] (the law's fields are then at the predicted poses)"},
        "downlink_est_s": {**_NUMS, "description": "latency compensation: estimated downlink delay [s]"},
        "uplink_est_s": {**_NUMS, "description": "latency compensation: estimated uplink delay [s]"},
        "safety_scale": {**_NUMS, "description": "safety layer: factor applied to each robot's v (1: untouched)"},
        "safety_guarded": {**_BOOLS, "description": "safety layer: edge below its margin threshold"},
        "poses": {**_ARR, "items": {**_NUMS, "minItems": 3, "maxItems": 3},
                  "description": "per robot [x m, y m, theta rad], world frame: the poses the law ran on "
                                 "(the newest reported; with latency compensation, the predicted)"},
    },
    "required": ["t", "t_run", "tick", "lateness_s", "missed", "compute_s"],
}

EVENT_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT,
    "title": "fleet.ControllerEvent",
    "description": "A run event: agents_spawned, start, agent_lost, agent_rejoined, "
                   "not_following (robot, reason state_age|foreign_ctl, state_age_s, ctl, policy, edges, "
                   "message), following (robot, not_following_s), "
                   "barrier_breach, barrier_cleared, angle_breach, angle_cleared, fault, stop, "
                   "state_rejected (robot, reason), agents_exited, counters (the last record: "
                   "commands_published, states_received, states_rejected, states_stale per robot; "
                   "unrecorded, queue_dropped).",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "run clock [s]"},
        "event": {"type": "string"},
        "robot": {"type": "integer"},
        "edges": {"type": "array", "description": "[[id_i, id_j], ...]"},
        "robots": {"type": "array", "items": {"type": "integer"}},
        "reason": {"type": "string"},
        "message": {"type": "string"},
    },
    "required": ["t", "event"],
}

# ------------------------------------------------------------------ channels

#: Per-robot leaves of a run log, with their schema names and JSON Schemas.
ROBOT_LEAVES: dict[str, tuple[str, dict[str, Any]]] = {
    wire.CMD: ("fleet.Command", CMD_SCHEMA),
    wire.STATE: ("fleet.State", STATE_SCHEMA),
    wire.LINK: ("fleet.LinkBatch", LINK_BATCH_SCHEMA),
    wire.TRUTH: ("fleet.Truth", TRUTH_SCHEMA),
}


@dataclass(frozen=True)
class Channel:
    """One channel of a run log: topic, schema name and JSON Schema, message encoding."""

    topic: str
    schema_name: str
    schema: dict[str, Any] | None
    encoding: str


def run_channels(fleet_id: str, robot_ids) -> list[Channel]:
    """Every channel of a run log, in the order writers register them."""
    out = [Channel(wire.robot_key(fleet_id, rid, leaf), name, schema, ENCODING_MSGPACK)
           for rid in robot_ids for leaf, (name, schema) in ROBOT_LEAVES.items()]
    out.append(Channel(wire.estop_key(fleet_id), ESTOP_SCHEMA["title"], ESTOP_SCHEMA, ENCODING_MSGPACK))
    out.append(Channel(DIAGNOSTICS_TOPIC, DIAGNOSTICS_SCHEMA["title"], DIAGNOSTICS_SCHEMA, ENCODING_JSON))
    out.append(Channel(EVENTS_TOPIC, EVENT_SCHEMA["title"], EVENT_SCHEMA, ENCODING_JSON))
    return out


def robot_topic(fleet_id: str, robot_id: int, leaf: str) -> str:
    """``fleet/{fleet}/robot/{id}/{leaf}``, as on the wire."""
    return wire.robot_key(fleet_id, robot_id, leaf)


_ROBOT_TOPIC = re.compile(r"^fleet/(?P<fleet>[^/]+)/robot/(?P<id>\d+)/(?P<leaf>[A-Za-z_]+)$")


def parse_robot_topic(topic: str) -> tuple[str, int, str] | None:
    """``(fleet_id, robot_id, leaf)`` of a robot topic, or None for any other topic."""
    m = _ROBOT_TOPIC.match(topic)
    if m is None:
        return None
    return m.group("fleet"), int(m.group("id")), m.group("leaf")


class _Stamped(msgspec.Struct):
    stamp: Annotated[float, msgspec.Meta(ge=0.0, lt=1e12)]


# the typed fast path (see fleet.net.wire): the stamp alone, the map's other fields skipped
_FAST_STAMP = msgspec.msgpack.Decoder(_Stamped).decode


def stamp_of(payload: bytes, default: float) -> float:
    """The ``stamp`` field of a msgpack map (a message's publish time in the log), or ``default``
    if there is no usable one."""
    try:
        return _FAST_STAMP(payload).stamp
    except (msgspec.DecodeError, TypeError):
        return _checked_stamp_of(payload, default)


def _checked_stamp_of(payload: bytes, default: float) -> float:
    """:func:`stamp_of` through msgpack (what refuses the typed path; its reference in tests)."""
    try:
        stamp = msgpack.unpackb(payload, raw=False).get("stamp")
    except Exception:  # not msgpack, not a map: recorded anyway, with the receive time
        return default
    if isinstance(stamp, (int, float)) and not isinstance(stamp, bool) and 0.0 <= stamp < 1e12:
        return float(stamp)
    return default


# ------------------------------------------------------------------ files


def resolve_log_path(template: str, name: str, override: str | os.PathLike[str] | None = None,
                     now: float | None = None) -> Path:
    """The run's log file.

    ``template`` (``logging.mcap``) may use ``{name}`` and ``{stamp}`` (UTC ``YYYYmmdd-HHMMSS``
    of ``now``). ``override`` (``--log``) replaces it; an existing directory there receives a
    file named by the template.

    Raises
    ------
    ConfigError
        The template has another placeholder or is malformed.
    """
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(time.time() if now is None else now))
    try:
        templated = Path(template.format(name=name, stamp=stamp))
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError("logging.mcap", f"only {{name}} and {{stamp}} may be used ({exc})", template) from None
    if override is None:
        return templated
    path = Path(override)
    return path / templated.name if path.is_dir() else path


def summary_path_for(log_path: str | os.PathLike[str]) -> Path:
    """``summary.json`` beside the log: ``DIR/STEM.summary.json`` for ``DIR/STEM.mcap``."""
    p = Path(log_path)
    return p.with_name(p.stem + ".summary.json")
