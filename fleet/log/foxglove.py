"""The formation as Foxglove shows it, once: topics, JSON Schemas and messages of the view.

One implementation for every way the view is made: the live Foxglove WebSocket server of
``fleet-controller --live`` (:mod:`fleet.run.live`), ``fleet-log export --format foxglove`` of a
recorded run and the ``run.mcap`` of ``fleet-sim --mode sampled --out DIR``
(:mod:`fleet.log.viewfile`). Each feeds a :class:`FleetView` the same records, in the order the
control loop handled them: the commands sent, the samples received (states, link batches,
ground truth), one diagnostics record per tick (:func:`fleet.run.protocol.diagnostics_record`,
as logged on ``/controller/diagnostics``) and the run's events. The view returns the messages to
publish. Pure: no I/O, no clock, no Foxglove SDK (importing it loads neither Zenoh nor the
runners).

=========================  ========================  =========================================
topic                      schema                    content (one message per tick, events apart)
=========================  ========================  =========================================
``/fleet/scene``           ``foxglove.SceneUpdate``  per robot an arrow at the pose the law ran
                                                     on and a faint one at its ground truth; per
                                                     edge a line coloured by its normalised
                                                     barrier margin (green 1, yellow 0.5, red at
                                                     or beyond a bound); the desired shape
                                                     fitted around the fleet's centroid
``/fleet/errors/edges``    ``fleet.EdgeErrors``      per edge e_ij [m] and its prescribed bounds
``/fleet/errors/angles``   ``fleet.AngleErrors``     per robot heading error [rad], its bounds
``/fleet/links``           ``fleet.LinkStats``       per robot state age, delays, link losses
``/fleet/log``             ``foxglove.Log``          controller events: start, breaches, agent
                                                     lost, not following (from the state ages),
                                                     faults, stop
=========================  ========================  =========================================

Every message is JSON (``json`` encoding, ``jsonschema`` schemas): Foxglove reads its well-known
schemas in JSON as in protobuf, the Plot panel charts the fields of the JSON ones
(``/fleet/errors/edges.edges[0].error``), and an export writes exactly the bytes the live server
sends. (The SDK's typed channels, e.g. ``SceneUpdateChannel``, would send protobuf built from
its message classes; one JSON encoding for every topic lets the export write the same bytes with
the ``mcap`` package, and any client -- the tests, ``@mcap/core`` -- decode them without protobuf
descriptors.) Times are the tick's time on the run's clock (wall clock in real time, virtual time in a
virtual run); the world frame is ``world``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleet.errors import WireError
from fleet.idlist import format_id_list
from fleet.log.accounting import LinkAccount
from fleet.log.recorder import encode_json
from fleet.log.summary import json_ready
from fleet.net import wire

__all__ = [
    "SCENE_TOPIC", "EDGE_ERRORS_TOPIC", "ANGLE_ERRORS_TOPIC", "LINKS_TOPIC", "LOG_TOPIC", "FRAME",
    "SCENE_UPDATE_SCHEMA", "LOG_SCHEMA", "EDGE_ERRORS_SCHEMA", "ANGLE_ERRORS_SCHEMA", "LINK_STATS_SCHEMA",
    "VIEW_CHANNELS", "TICK_TOPICS", "LOG_LEVELS", "ViewMessage", "FleetView", "as_logged", "encode", "margin_color",
    "fit_shape", "foxglove_time", "describe_event", "EDGE_LABELS_MAX",
]

SCENE_TOPIC = "/fleet/scene"
EDGE_ERRORS_TOPIC = "/fleet/errors/edges"
ANGLE_ERRORS_TOPIC = "/fleet/errors/angles"
LINKS_TOPIC = "/fleet/links"
LOG_TOPIC = "/fleet/log"
#: The frame every pose of the scene is in.
FRAME = "world"

#: foxglove.Log levels.
LOG_LEVELS = {"DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}

# ------------------------------------------------------------------ JSON Schemas

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}


def _obj(title: str, properties: Mapping[str, Any], description: str = "", required: Sequence[str] | None = None
         ) -> dict[str, Any]:
    out: dict[str, Any] = {"title": title, "type": "object"}
    if description:
        out["description"] = description
    out["properties"] = dict(properties)
    out["required"] = list(properties if required is None else required)
    return out


def _array(items: Mapping[str, Any], description: str = "") -> dict[str, Any]:
    return {"type": "array", "items": dict(items), **({"description": description} if description else {})}


_TIME = _obj("time", {"sec": {"type": "integer", "minimum": 0},
                      "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}})
_DURATION = _obj("duration", {"sec": {"type": "integer"},
                              "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}})
_VECTOR3 = _obj("foxglove.Vector3", {"x": _NUM, "y": _NUM, "z": _NUM})
_POINT3 = _obj("foxglove.Point3", {"x": _NUM, "y": _NUM, "z": _NUM})
_QUATERNION = _obj("foxglove.Quaternion", {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
_POSE = _obj("foxglove.Pose", {"position": _VECTOR3, "orientation": _QUATERNION})
_COLOR = _obj("foxglove.Color", {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}, "RGBA, each in [0, 1]")
_ARROW = _obj("foxglove.ArrowPrimitive", {
    "pose": _POSE, "shaft_length": _NUM, "shaft_diameter": _NUM, "head_length": _NUM, "head_diameter": _NUM,
    "color": _COLOR}, "An arrow; identity orientation points along +x")
_LINE = _obj("foxglove.LinePrimitive", {
    "type": {"title": "foxglove.LineType", "enum": [0, 1, 2],
             "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST (pairs of points)"},
    "pose": _POSE, "thickness": _NUM, "scale_invariant": {"type": "boolean"}, "points": _array(_POINT3),
    "color": _COLOR, "colors": _array(_COLOR), "indices": _array({"type": "integer", "minimum": 0})})
_TEXT = _obj("foxglove.TextPrimitive", {
    "pose": _POSE, "billboard": {"type": "boolean"}, "font_size": _NUM, "scale_invariant": {"type": "boolean"},
    "color": _COLOR, "text": {"type": "string"}})
_SPHERE = _obj("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR})
_UNUSED = {"type": "object", "description": "not used by this view (always empty)"}
_ENTITY = _obj("foxglove.SceneEntity", {
    "timestamp": _TIME, "frame_id": {"type": "string"},
    "id": {"type": "string", "description": "replaces the entity of the same id on the topic"},
    "lifetime": _DURATION, "frame_locked": {"type": "boolean"},
    "metadata": _array(_obj("foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}})),
    "arrows": _array(_ARROW), "cubes": _array({**_UNUSED, "title": "foxglove.CubePrimitive"}),
    "spheres": _array(_SPHERE), "cylinders": _array({**_UNUSED, "title": "foxglove.CylinderPrimitive"}),
    "lines": _array(_LINE), "triangles": _array({**_UNUSED, "title": "foxglove.TriangleListPrimitive"}),
    "texts": _array(_TEXT), "models": _array({**_UNUSED, "title": "foxglove.ModelPrimitive"}),
}, "A visual element of the scene: primitives sharing one frame")

SCENE_UPDATE_SCHEMA: dict[str, Any] = _obj("foxglove.SceneUpdate", {
    "deletions": _array(_obj("foxglove.SceneEntityDeletion", {
        "timestamp": _TIME, "type": {"enum": [0, 1], "description": "0 MATCHING_ID, 1 ALL"},
        "id": {"type": "string"}})),
    "entities": _array(_ENTITY),
}, "The formation at one tick: robots (reported and true poses), edges coloured by margin, desired shape")

LOG_SCHEMA: dict[str, Any] = _obj("foxglove.Log", {
    "timestamp": _TIME,
    "level": {"enum": [0, 1, 2, 3, 4, 5], "description": "0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},
    "message": {"type": "string"},
    "name": {"type": "string", "description": "the controller event (start, barrier_breach, agent_lost, ...)"},
    "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0},
}, "A controller event as a log line")

_TICK_HEAD = {
    "timestamp": _TIME,
    "t_run": {"type": "number", "description": "controller time t - t0 [s]"},
    "tick": {"type": "integer", "description": "schedule index k"},
}

EDGE_ERRORS_SCHEMA: dict[str, Any] = _obj("fleet.EdgeErrors", {
    **_TICK_HEAD,
    "worst_margin": {**_NUM_OR_NULL, "description": "smallest edge margin of the tick"},
    "edges": _array(_obj("fleet.EdgeError", {
        "edge": {"type": "string", "description": "'i-j', robot ids"},
        "error": {**_NUM_OR_NULL, "description": "e_ij = d_ij - d_des [m], from the poses the law ran on"},
        "upper": {**_NUM_OR_NULL, "description": "prescribed upper bound alpha-bar(t) [m]"},
        "lower": {**_NUM_OR_NULL, "description": "prescribed lower bound -alpha-underline(t) [m]"},
        "margin": {**_NUM_OR_NULL, "description": "normalised distance to the bounds (1 centred, 0 on a bound)"},
        "breach": {"type": "boolean"},
        "stale": {"type": "boolean", "description": "touches a lost robot"},
    }), "per edge, in formation.edges order"),
}, "Distance errors against their prescribed bounds, per edge, at one tick")

ANGLE_ERRORS_SCHEMA: dict[str, Any] = _obj("fleet.AngleErrors", {
    **_TICK_HEAD,
    "robots": _array(_obj("fleet.AngleError", {
        "robot": {"type": "integer"},
        "error": {**_NUM_OR_NULL, "description": "theta_i - theta_id [rad]"},
        "upper": {**_NUM_OR_NULL, "description": "theta_max beta_theta(t) [rad]"},
        "lower": {**_NUM_OR_NULL, "description": "-theta_max beta_theta(t) [rad]"},
        "margin": {**_NUM_OR_NULL, "description": "1 - |error| / upper"},
        "breach": {"type": "boolean"},
    }), "per robot, in robots order"),
}, "Heading errors against their prescribed bounds, per robot, at one tick")

LINK_STATS_SCHEMA: dict[str, Any] = _obj("fleet.LinkStats", {
    **_TICK_HEAD,
    "lateness_s": {**_NUM_OR_NULL, "description": "tick start - scheduled time [s]"},
    "missed": {"type": "integer", "description": "ticks skipped so far"},
    "robots": _array(_obj("fleet.RobotLink", {
        "robot": {"type": "integer"},
        "state_age_s": {**_NUM_OR_NULL, "description": "time since the newest state was received [s]"},
        "following": {"type": "boolean", "description": "state_age_s within runtime.max_state_age_s"},
        "lost": {"type": "boolean", "description": "the robot's agent is lost"},
        "cmd_lag": {"type": ["integer", "null"], "description": "commands sent its newest state does not reflect"},
        "cmd_delay_s": {**_NUM_OR_NULL, "description": "newest delivered command: arrival at the firmware - "
                                                      "send stamp [s] (the whole path)"},
        "uplink_delay_s": {**_NUM_OR_NULL, "description": "newest state: receive time - report stamp [s]"},
        "cmd_loss": {**_NUM_OR_NULL, "description": "commands the downlink lost / commands it handled, so far"},
        "uplink_loss": {**_NUM_OR_NULL, "description": "states the uplink lost / states reported, so far"},
        "cmd_sent": {"type": "integer", "description": "distinct commands sent so far"},
        "cmd_delivered": {"type": "integer", "description": "distinct commands the link delivered so far"},
    }), "per robot, in robots order"),
}, "Per-robot link statistics at one tick")

#: (topic, JSON Schema) of every channel of the view, in the order writers register them.
VIEW_CHANNELS: tuple[tuple[str, dict[str, Any]], ...] = (
    (SCENE_TOPIC, SCENE_UPDATE_SCHEMA),
    (EDGE_ERRORS_TOPIC, EDGE_ERRORS_SCHEMA),
    (ANGLE_ERRORS_TOPIC, ANGLE_ERRORS_SCHEMA),
    (LINKS_TOPIC, LINK_STATS_SCHEMA),
    (LOG_TOPIC, LOG_SCHEMA),
)
#: The topics with one message per tick.
TICK_TOPICS = (SCENE_TOPIC, EDGE_ERRORS_TOPIC, ANGLE_ERRORS_TOPIC, LINKS_TOPIC)
#: Run events whose ``/fleet/log`` line comes from the ticks' diagnostics instead (a robot's state
#: age or controller crossing into and out of "following"), so a log without the events -- one
#: written before they existed -- shows the same lines.
TICK_DERIVED_EVENTS = ("not_following", "following")


@dataclass(frozen=True)
class ViewMessage:
    """One message of the view: topic, log time [s] (the run's clock) and the JSON object."""

    topic: str
    t: float
    message: dict[str, Any]

    @property
    def log_time_ns(self) -> int:
        return max(int(round(self.t * 1e9)), 0)


def as_logged(t: float) -> float:
    """A time [s] as a run log reads it back (integer nanoseconds times 1e-9): what a live sink
    hands :meth:`FleetView.received`, so the live view and the export of its log agree to the bit."""
    return round(t * 1e9) * 1e-9


def encode(message: Mapping[str, Any]) -> bytes:
    """A view message as compact, strict JSON (a non-finite number becomes null), through
    orjson as the run log's records are: a 100-robot scene (robots, edges, labels) took 2.7 ms
    through ``json.dumps``, most of a virtual-time run's view file."""
    return encode_json(message)


# ------------------------------------------------------------------ primitives


def foxglove_time(t: float) -> dict[str, int]:
    """t [s] as Foxglove's {sec, nsec} (clamped at 0)."""
    ns = max(int(round(t * 1e9)), 0)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


_ZERO_DURATION = {"sec": 0, "nsec": 0}
_LINE_LIST = 2
#: Edges labelled with their distance error in the scene: all of a formation up to this many
#: edges, otherwise the ones closest to a bound (as the figures' envelope panels do).
EDGE_LABELS_MAX = 12


def _pose(x: float, y: float, theta: float = 0.0, z: float = 0.0) -> dict[str, Any]:
    half = 0.5 * theta
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}}


_IDENTITY = _pose(0.0, 0.0)


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


#: Robot colours (matplotlib's tab10), cycled.
_PALETTE = ((0.122, 0.467, 0.706), (1.0, 0.498, 0.055), (0.173, 0.627, 0.173), (0.58, 0.404, 0.741),
            (0.549, 0.337, 0.294), (0.89, 0.467, 0.761), (0.498, 0.498, 0.498), (0.737, 0.741, 0.133),
            (0.09, 0.745, 0.812), (0.839, 0.153, 0.157))
_GREY = (0.6, 0.6, 0.6)
_GREY_COLORS = (_color(*_GREY, 0.3), _color(*_GREY, 1.0))  # a lost robot's (truth, pose)
_GREY_COLOR = _GREY_COLORS[1]
#: Line widths of an edge in the scene [m]: measured on fresh states, and on a stale one.
EDGE_THICKNESS, STALE_EDGE_THICKNESS = 0.03, 0.015
_DESIRED = _color(0.35, 0.55, 1.0, 0.45)
_WHITE = _color(1.0, 1.0, 1.0, 0.9)


def margin_color(margin: float | None) -> dict[str, float]:
    """The colour of an edge of normalised margin ``margin``: green at 1 (centred), yellow at 0.5,
    red at 0 (on a bound) and beyond; grey when unknown."""
    if margin is None or not math.isfinite(margin):
        return _color(*_GREY)
    m = min(max(margin, 0.0), 1.0)
    return _color(min(1.0, 2.0 * (1.0 - m)), min(1.0, 2.0 * m), 0.0, 1.0)


def _arrow(x: float, y: float, theta: float, color: dict[str, float], z: float = 0.0) -> dict[str, Any]:
    return {"pose": _pose(x, y, theta, z), "shaft_length": 0.2, "shaft_diameter": 0.04, "head_length": 0.1,
            "head_diameter": 0.09, "color": color}


def _lines(points: list[dict[str, float]], color: dict[str, float], thickness: float) -> dict[str, Any]:
    return {"type": _LINE_LIST, "pose": _IDENTITY, "thickness": thickness, "scale_invariant": False,
            "points": points, "color": color, "colors": [], "indices": []}


def _text(x: float, y: float, text: str, color: dict[str, float], z: float = 0.15) -> dict[str, Any]:
    return {"pose": _pose(x, y, 0.0, z), "billboard": True, "font_size": 14.0, "scale_invariant": True,
            "color": color, "text": text}


def _entity(stamp: dict[str, int], entity_id: str, *, arrows: Iterable = (), lines: Iterable = (),
            texts: Iterable = (), spheres: Iterable = ()) -> dict[str, Any]:
    return {"timestamp": stamp, "frame_id": FRAME, "id": entity_id, "lifetime": _ZERO_DURATION,
            "frame_locked": False, "metadata": [], "arrows": list(arrows), "cubes": [], "spheres": list(spheres),
            "cylinders": [], "lines": list(lines), "triangles": [], "texts": list(texts), "models": []}


def _point(x: float, y: float, z: float = 0.0) -> dict[str, float]:
    return {"x": x, "y": y, "z": z}


def fit_shape(desired: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """The desired shape placed on the fleet: ``desired`` (n, 2) [m] rotated (or mirrored and
    rotated: a distance-only formation cannot tell them apart) to best fit ``positions`` (n, 2)
    [m] in the least-squares sense, centred on their centroid. Returns (n, 2) [m]."""
    p = np.asarray(positions, float)
    c = p.mean(axis=0)
    b = p - c
    a0 = np.asarray(desired, float) - np.asarray(desired, float).mean(axis=0)
    best, best_err = a0 + c, math.inf
    for flip in (1.0, -1.0):
        a = a0 * (1.0, flip)
        dot = float(np.sum(a * b))
        cross = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
        ang = math.atan2(cross, dot)
        rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
        fit = a @ rot.T
        err = float(np.sum((fit - b) ** 2))
        if err < best_err:
            best, best_err = fit + c, err
    return best


def _num(x: Any) -> float | None:
    """A finite float, or None."""
    if x is None or isinstance(x, bool):
        return None
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _at(values: Any, k: int) -> Any:
    if isinstance(values, (list, tuple)) and k < len(values):
        return values[k]
    return None


def _numbers(values: Any, n: int) -> list[float | None]:
    """``[_num(_at(values, k)) for k in range(n)]`` in one pass: a diagnostics record's column
    is a list of finite floats and Nones, taken as it is (``x - x == 0`` is false for inf and
    NaN), anything else through :func:`_num`."""
    if not isinstance(values, (list, tuple)):
        return [None] * n
    out = [x if type(x) is float and x - x == 0.0 else _num(x) for x in values[:n]]
    return out + [None] * (n - len(out))


def _flags(values: Any, n: int) -> list[bool]:
    """``[bool(_at(values, k)) for k in range(n)]``."""
    if not isinstance(values, (list, tuple)):
        return [False] * n
    out = [bool(x) for x in values[:n]]
    return out + [False] * (n - len(out))


def _labelled_edges(margins: list[float | None], errors: list[float | None]) -> set[int] | None:
    """The edges whose error the scene writes beside them: every one (None) up to
    :data:`EDGE_LABELS_MAX` edges; beyond, the EDGE_LABELS_MAX closest to a bound (a hundred
    robots' 197 labels cover the formation; every edge's colour still shows its margin)."""
    if len(margins) <= EDGE_LABELS_MAX:
        return None
    known = [k for k, e in enumerate(errors) if e is not None]
    known.sort(key=lambda k: (math.inf if margins[k] is None else margins[k], k))
    return set(known[:EDGE_LABELS_MAX])


def _robot_ids(items: Any) -> str:
    """[1, 2, 3, 7] -> '1-3, 7' (robot ids as the command line writes them)."""
    if isinstance(items, (list, tuple)) and items and all(isinstance(i, int) for i in items):
        return format_id_list(sorted(items))
    return _ids(items or [])


def _ids(items: Any) -> str:
    """[[1, 2], [2, 3]] -> '1-2, 2-3'; [1, 3] -> '1, 3'."""
    if not isinstance(items, (list, tuple)):
        return str(items)
    return ", ".join("-".join(map(str, e)) if isinstance(e, (list, tuple)) else str(e) for e in items)


# ------------------------------------------------------------------ the view


class _Robot:
    """What the view knows of one robot besides the tick records."""

    __slots__ = ("account", "state_seq", "pose", "truth", "uplink_delay", "following")

    def __init__(self, rid: int) -> None:
        self.account = LinkAccount(rid)
        self.state_seq = -1
        self.pose: tuple[float, float, float] | None = None  # newest reported (when the log has no poses)
        self.truth: tuple[float, float, float] | None = None
        self.uplink_delay: float | None = None
        self.following = True


class FleetView:
    """The view of one run, fed in the loop's order (see the module docstring).

    Parameters
    ----------
    fleet_id : str
    robot_ids : ids in config order (per-robot lists of the diagnostics follow it).
    edges : [[id_i, id_j], ...] in config order.
    desired_positions : (n, 2) one realisation of the desired shape [m].
    max_state_age_s : a robot whose newest state is older at a tick is not following
        (``runtime.max_state_age_s``).
    """

    def __init__(self, fleet_id: str, robot_ids: Sequence[int], edges: Sequence[Sequence[int]],
                 desired_positions: np.ndarray, max_state_age_s: float = 1.0) -> None:
        self.fleet_id = fleet_id
        self.robot_ids = tuple(int(r) for r in robot_ids)
        self.edges = [(int(i), int(j)) for i, j in edges]
        self.index = {rid: k for k, rid in enumerate(self.robot_ids)}
        self.edge_index = [(self.index[i], self.index[j]) for i, j in self.edges]
        self.edge_names = [f"{i}-{j}" for i, j in self.edges]
        self.desired = np.asarray(desired_positions, float).reshape(len(self.robot_ids), 2)
        self.max_state_age_s = float(max_state_age_s)
        self.robots = {rid: _Robot(rid) for rid in self.robot_ids}
        self._robot_colors = [(_color(*base, 0.3), _color(*base, 1.0))
                              for base in (_PALETTE[k % len(_PALETTE)] for k in range(len(self.robot_ids)))]
        self._topics = {wire.robot_key(fleet_id, rid, leaf): (rid, leaf) for rid in self.robot_ids
                        for leaf in (wire.STATE, wire.TRUTH, wire.LINK)}
        self.undecodable = 0

    @classmethod
    def from_config(cls, config) -> FleetView:
        """The view of a run of ``config`` (a :class:`fleet.config.FleetConfig`)."""
        formation = config.control.formation
        return cls(config.fleet_id, config.robot_ids, [list(e) for e in formation.edges_ids],
                   formation.desired_positions, config.runtime.max_state_age_s)

    # ------------------------------------------------------------------ inputs

    def command(self, robot_id: int, payload: bytes, command: wire.Command | None = None) -> None:
        """A command as sent (its seq and stamp feed the link accounting): its ``payload``, or
        ``command``, the same decoded (a sink's, from the loop: not decoded twice)."""
        robot = self.robots.get(robot_id)
        if robot is None:
            return
        if command is None:
            try:
                command = wire.decode_command(payload)
            except WireError:
                self.undecodable += 1
                return
        robot.account.on_command(command.seq, command.stamp)

    def received(self, key: str, t: float, payload: bytes | None, message: Any = None) -> None:
        """A state, link batch or truth sample on ``key``, received at ``t`` [s] (as logged:
        :func:`as_logged`): its ``payload``, or ``message``, the payload the control loop
        already decoded (a sink's sample; the same values, not decoded twice)."""
        where = self._topics.get(key)
        if where is None:
            return
        rid, leaf = where
        robot = self.robots[rid]
        try:
            if leaf == wire.STATE:
                s = message if message is not None else wire.decode_state(payload)
                robot.uplink_delay = t - s.stamp
                if s.seq > robot.state_seq or s.seq == 0:  # the controller's rule (a restarted agent starts at 0)
                    robot.state_seq = s.seq
                    robot.pose = (s.x, s.y, s.theta)
            elif leaf == wire.TRUTH:
                tr = message if message is not None else wire.decode_truth(payload)
                robot.truth = (tr.x, tr.y, tr.theta)
            elif message is not None:  # in process: the agent's rows (or a map)
                robot.account.on_event_rows(wire.link_rows_of(message))
            else:  # a payload: its events as rows, without a map each
                robot.account.on_event_rows(wire.link_event_rows(payload))
        except WireError:
            self.undecodable += 1

    def tick(self, diag: Mapping[str, Any], topics: Iterable[str] | None = None) -> list[ViewMessage]:
        """The messages of one tick from its diagnostics record: those of ``topics`` (default
        :data:`TICK_TOPICS`, all of them) and ``/fleet/log`` lines for robots that stop or resume
        following (their state age crossing ``max_state_age_s``), which are always tracked."""
        t = float(diag["t"])
        want = TICK_TOPICS if topics is None else tuple(topics)
        stamp = foxglove_time(t)
        out = [ViewMessage(LOG_TOPIC, t, m) for m in self._following(stamp, diag)]
        head = {"timestamp": stamp, "t_run": _num(diag.get("t_run")), "tick": int(diag.get("tick") or 0)}
        built = []
        if SCENE_TOPIC in want:
            built.append(ViewMessage(SCENE_TOPIC, t, self.scene(stamp, diag)))
        if EDGE_ERRORS_TOPIC in want:
            built.append(ViewMessage(EDGE_ERRORS_TOPIC, t, {**head, **self._edge_errors(diag)}))
        if ANGLE_ERRORS_TOPIC in want:
            built.append(ViewMessage(ANGLE_ERRORS_TOPIC, t, {**head, **self._angle_errors(diag)}))
        if LINKS_TOPIC in want:
            built.append(ViewMessage(LINKS_TOPIC, t, {**head, **self._links(diag)}))
        return built + out

    def event(self, event: Mapping[str, Any]) -> list[ViewMessage]:
        """A run event (``{"t": ..., "event": name, ...}``, as logged) as a ``/fleet/log`` line
        (none for :data:`TICK_DERIVED_EVENTS`)."""
        t = _num(event.get("t"))
        name = str(event.get("event", "event"))
        if t is None or name in TICK_DERIVED_EVENTS:
            return []
        level, text = describe_event(name, event)
        return [ViewMessage(LOG_TOPIC, t, _log(foxglove_time(t), level, name, text))]

    # ------------------------------------------------------------------ builders

    def poses(self, diag: Mapping[str, Any]) -> list[tuple[float, float, float] | None]:
        """Per robot the pose the law ran on (the diagnostics' ``poses``; for a log without
        them, the newest reported state), None where unknown."""
        rows = diag.get("poses")
        if isinstance(rows, list) and len(rows) == len(self.robot_ids):
            out = []
            for row in rows:
                vals = _numbers(row, 3) if isinstance(row, (list, tuple)) and len(row) == 3 else [None]
                out.append(None if None in vals else (vals[0], vals[1], vals[2]))
            return out
        return [self.robots[rid].pose for rid in self.robot_ids]

    def scene(self, stamp: dict[str, int], diag: Mapping[str, Any]) -> dict[str, Any]:
        """The ``foxglove.SceneUpdate`` of a tick."""
        poses = self.poses(diag)
        lost = set(diag.get("lost") or ())
        m = len(self.edge_index)
        margins, errors = _numbers(diag.get("edge_margin"), m), _numbers(diag.get("distance_errors"), m)
        stale_edges = _flags(diag.get("stale_edges"), m)
        entities = []
        colors, robots = self._robot_colors, self.robots
        for k, rid in enumerate(self.robot_ids):
            robot = robots[rid]
            faint, solid = _GREY_COLORS if rid in lost else colors[k]  # shared: the same values every tick
            arrows, texts = [], []
            pose = poses[k]
            if robot.truth is not None:
                arrows.append(_arrow(*robot.truth, faint, z=-0.01))
            if pose is not None:
                arrows.append(_arrow(*pose, solid))
                label = str(rid) + (" lost" if rid in lost else "" if robot.following else " not following")
                texts.append(_text(pose[0], pose[1], label, solid, z=0.2))
            entities.append(_entity(stamp, f"robot/{rid}", arrows=arrows, texts=texts))
        texts = []
        labelled = _labelled_edges(margins, errors)
        # two line lists, coloured per point: the edges measured on fresh states (thick, by their
        # margin) and those on a stale one (thin, grey), each edge two consecutive points
        fresh, fresh_colors, stale_points = [], [], []
        for k, (a, b) in enumerate(self.edge_index):
            pa, pb = poses[a], poses[b]
            if pa is None or pb is None:
                continue
            ends = (_point(pa[0], pa[1]), _point(pb[0], pb[1]))
            if stale_edges[k]:
                stale_points += ends
            else:
                fresh += ends
                color = margin_color(margins[k])
                fresh_colors += (color, color)
            e = errors[k]
            if e is not None and (labelled is None or k in labelled):
                texts.append(_text(0.5 * (pa[0] + pb[0]), 0.5 * (pa[1] + pb[1]), f"{e:+.3f}", _WHITE, z=0.05))
        lines = []
        if fresh:
            lines.append({**_lines(fresh, fresh_colors[0], EDGE_THICKNESS), "colors": fresh_colors})
        if stale_points:
            lines.append(_lines(stale_points, _GREY_COLOR, STALE_EDGE_THICKNESS))
        entities.append(_entity(stamp, "edges", lines=lines, texts=texts))
        known = [p for p in poses if p is not None]
        desired_lines = []
        if len(known) == len(poses) and poses:
            fit = fit_shape(self.desired, np.array([(p[0], p[1]) for p in known])).tolist()
            pts = []
            for a, b in self.edge_index:
                (xa, ya), (xb, yb) = fit[a], fit[b]
                pts += [_point(xa, ya, -0.02), _point(xb, yb, -0.02)]
            desired_lines.append(_lines(pts, _DESIRED, 0.012))
        entities.append(_entity(stamp, "desired", lines=desired_lines))
        return {"deletions": [], "entities": entities}

    def _edge_errors(self, diag: Mapping[str, Any]) -> dict[str, Any]:
        m = len(self.edge_names)
        errors, upper = _numbers(diag.get("distance_errors"), m), _numbers(diag.get("alpha_upper"), m)
        lower, margins = _numbers(diag.get("alpha_lower"), m), _numbers(diag.get("edge_margin"), m)
        breach, stale = _flags(diag.get("edge_breach"), m), _flags(diag.get("stale_edges"), m)
        rows = [{"edge": name, "error": e, "upper": up, "lower": None if low is None else -low, "margin": mg,
                 "breach": b, "stale": st}
                for name, e, up, low, mg, b, st in zip(self.edge_names, errors, upper, lower, margins, breach, stale)]
        finite = [r["margin"] for r in rows if r["margin"] is not None]
        return {"worst_margin": min(finite) if finite else None, "edges": rows}

    def _angle_errors(self, diag: Mapping[str, Any]) -> dict[str, Any]:
        n = len(self.robot_ids)
        errors, bound = _numbers(diag.get("theta_error"), n), _numbers(diag.get("theta_bound"), n)
        margins, breach = _numbers(diag.get("angle_margin"), n), _flags(diag.get("angle_breach"), n)
        rows = [{"robot": rid, "error": e, "upper": b, "lower": None if b is None else -b, "margin": mg,
                 "breach": br}
                for rid, e, b, mg, br in zip(self.robot_ids, errors, bound, margins, breach)]
        return {"robots": rows}

    def _links(self, diag: Mapping[str, Any]) -> dict[str, Any]:
        ages, lags = _numbers(diag.get("state_ages"), len(self.robot_ids)), diag.get("cmd_lag")
        lost = set(diag.get("lost") or ())
        rows = []
        for k, rid in enumerate(self.robot_ids):
            robot = self.robots[rid]
            acc = robot.account
            handled = acc.seen - acc.rejected
            reported = acc.states_reported
            lag = _at(lags, k)
            rows.append({
                "robot": rid, "state_age_s": ages[k], "following": robot.following,
                "lost": rid in lost, "cmd_lag": int(lag) if isinstance(lag, (int, float)) else None,
                "cmd_delay_s": acc.path_delays.last,
                "uplink_delay_s": robot.uplink_delay,
                "cmd_loss": (1.0 - acc.delivered / handled) if handled > 0 else None,
                "uplink_loss": (1.0 - acc.states_delivered / reported) if reported else None,
                "cmd_sent": acc.sent, "cmd_delivered": acc.delivered,
            })
        return {"lateness_s": _num(diag.get("lateness_s")), "missed": int(diag.get("missed") or 0), "robots": rows}

    def _following(self, stamp: dict[str, int], diag: Mapping[str, Any]) -> list[dict[str, Any]]:
        """Log lines for robots whose state age crossed ``max_state_age_s`` at this tick."""
        ages = _numbers(diag.get("state_ages"), len(self.robot_ids))
        lost = set(diag.get("lost") or ())
        others = diag.get("foreign_ctl")
        others = others if isinstance(others, Mapping) else {}
        out = []
        for k, rid in enumerate(self.robot_ids):
            age = ages[k]
            other = others.get(str(rid))
            robot = self.robots[rid]
            following = age is not None and age <= self.max_state_age_s and other is None
            if following == robot.following or rid in lost:
                continue
            robot.following = following
            if following:
                out.append(_log(stamp, LOG_LEVELS["INFO"], "following",
                                f"robot {rid} following again (newest state {age:.2f} s old)"))
            elif other is not None:
                out.append(_log(stamp, LOG_LEVELS["WARNING"], "not_following",
                                f"robot {rid} not following: its reports show controller {other}, not this one"))
            else:
                how = "none received" if age is None else f"newest state {age:.2f} s old"
                out.append(_log(stamp, LOG_LEVELS["WARNING"], "not_following",
                                f"robot {rid} not following: {how} (runtime.max_state_age_s = "
                                f"{self.max_state_age_s:g} s)"))
        return out


def _log(stamp: dict[str, int], level: int, name: str, text: str) -> dict[str, Any]:
    return {"timestamp": stamp, "level": level, "message": text, "name": name, "file": "", "line": 0}


def describe_event(name: str, ev: Mapping[str, Any]) -> tuple[int, str]:
    """(foxglove.Log level, one line) of a run event."""
    info, warn, error = LOG_LEVELS["INFO"], LOG_LEVELS["WARNING"], LOG_LEVELS["ERROR"]
    at = f" at t = {ev['t_run']:.2f} s" if isinstance(ev.get("t_run"), (int, float)) else ""
    if name == "start":
        return info, (f"run started: {ev.get('law')}, {ev.get('n_ticks')} ticks at {ev.get('rate_hz')} Hz "
                      f"(on agent loss: {ev.get('on_agent_loss')})")
    if name == "stop":
        code = ev.get("exit_code")
        return (error if code not in (0, None) else info), (
            f"run stopped: {ev.get('reason')} after {ev.get('ticks')} ticks ({ev.get('missed')} missed)"
            + (f", lost: {_ids(ev['lost'])}" if ev.get("lost") else ""))
    if name == "barrier_breach":
        margins = ev.get("margins") or []
        worst = min((m for m in margins if isinstance(m, (int, float))), default=None)
        return warn, (f"barrier breach on edge {_ids(ev.get('edges'))}{at}"
                      + (f" (margin {worst:+.3f})" if worst is not None else ""))
    if name == "barrier_cleared":
        return info, f"edge {_ids(ev.get('edges'))} back inside its bounds{at}"
    if name == "angle_breach":
        return warn, f"heading bound breached by robot {_ids(ev.get('robots'))}{at}"
    if name == "angle_cleared":
        return info, f"heading of robot {_ids(ev.get('robots'))} back inside its bound{at}"
    if name == "agent_lost":
        age = ev.get("state_age_s")
        return error, (f"robot {ev.get('robot')} lost (its agent's liveliness token went away; policy "
                       f"{ev.get('policy')}" + (f"; newest state {age:.2f} s old" if isinstance(age, (int, float))
                                                else "") + f"); edges {_ids(ev.get('edges') or [])}")
    if name == "agent_rejoined":
        return info, f"robot {ev.get('robot')} rejoined"
    if name == "breach_response":
        return error, (f"on_breach: {ev.get('policy')}{at} (tick {ev.get('tick')}): robots "
                       f"{_robot_ids(ev.get('robots'))} commanded v = w = 0 ({ev.get('held')} held)")
    if name == "stops_confirmed":
        if ev.get("confirmed"):
            return info, f"every robot confirmed its stop ({ev.get('wait_s', 0.0):.2f} s)"
        return error, f"stop not confirmed by robots {_robot_ids(ev.get('unconfirmed'))}"
    if name == "fault":
        return error, f"fault ({ev.get('reason')}): {ev.get('message')}"
    if name == "state_rejected":
        return warn, f"robot {ev.get('robot')}: state rejected: {ev.get('reason')}"
    if name == "not_following":
        return warn, f"robot {ev.get('robot')} not following" + (f": {ev['message']}" if ev.get("message") else "")
    rest = {k: v for k, v in ev.items() if k not in ("t", "event")}
    text = json.dumps(json_ready(rest), separators=(",", ":"), default=str)
    level = LOG_LEVELS["DEBUG"] if name == "counters" else info
    return level, f"{name}: {text[:300]}" if rest else name
