"""The wire protocol (CONTRACTS.md section 3): key expressions, messages, msgpack codecs.

Every payload is a msgpack map. Decoders accept extra fields (ignored, so the protocol can
grow) and raise :class:`fleet.errors.WireError` for anything else that is wrong: not msgpack,
not a map, a missing field, a wrong type (a bool is not an int; an int is accepted for a
float), a non-finite number, an absurd velocity (``|v|`` or ``|w|`` > :data:`MAX_SPEED`), a
negative sequence number or one above :data:`MAX_SEQ`. A decoder raises nothing but ``WireError``.

Key expressions (``{fleet}`` = ``fleet_id``, ``{id}`` = robot id)

========================================  =====================  ===============================
``fleet/{fleet}/robot/{id}/cmd``          controller -> agent    :class:`Command`
``fleet/{fleet}/robot/{id}/state``        agent -> controller    :class:`State` (through uplink)
``fleet/{fleet}/robot/{id}/alive``        agent                  liveliness token
``fleet/{fleet}/estop``                   anyone -> all agents   any payload
``fleet/{fleet}/robot/{id}/link``         agent -> recorder      link/firmware event batch
``fleet/{fleet}/robot/{id}/truth``        agent -> recorder      :class:`Truth` (never delayed)
``fleet/{fleet}/controller/{ctl}``        controller             liveliness token: ``ctl`` drives
``fleet/{fleet}/controller/claim/{ctl}``  controller             liveliness token: ``ctl`` claims
========================================  =====================  ===============================

Exclusive control (:mod:`fleet.run.claim`): ``ctl`` is a controller's Zenoh session id (32 hex
digits). A controller stamps it on every :class:`Command`; an agent obeys one ``ctl`` at a time and
reports it in every :class:`State` (``None`` before the first command and after a release). Both
fields are optional on the wire: a command without ``ctl`` comes from one anonymous controller
(``None``), a state without it obeys nobody known, so a peer that speaks only the original fields
still works.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable
from typing import Annotated, Any, NamedTuple

import msgpack
import msgspec
import numpy as np

from fleet.errors import WireError

__all__ = [
    "MAX_SPEED", "MAX_SEQ", "MAX_CTL_LEN", "PREFIX",
    "CMD", "STATE", "ALIVE", "ESTOP", "LINK", "TRUTH", "CONTROLLER", "CLAIM", "LINK_EVENTS",
    "cmd_key", "state_key", "alive_key", "estop_key", "link_key", "truth_key", "robot_key",
    "controller_key", "claim_key", "ctl_of_key",
    "Command", "State", "Truth", "TRUTHS", "TruthRows", "STATES", "StateRows", "ROWS_OF", "LinkRows", "link_rows_of",
    "encode_command", "encode_commands", "decode_command", "encode_state", "decode_state",
    "encode_truth", "decode_truth", "encode_link_batch", "decode_link_batch",
    "truth_rows", "link_events", "link_event_rows", "event_rows",
]

#: Largest accepted velocity magnitude [m/s or rad/s]; larger is a corrupt message.
MAX_SPEED = 1e6
#: Largest accepted integer (sequence numbers are signed 64-bit everywhere downstream).
MAX_SEQ = 2**63 - 1
#: Longest accepted controller id (``ctl``); a Zenoh session id is 32 hex digits.
MAX_CTL_LEN = 64

PREFIX = "fleet"
CMD = "cmd"
STATE = "state"
ALIVE = "alive"
ESTOP = "estop"
LINK = "link"
TRUTH = "truth"
CONTROLLER = "controller"
CLAIM = "claim"


# ------------------------------------------------------------------ key expressions


def robot_key(fleet: str, robot_id: int | str, leaf: str) -> str:
    """``fleet/{fleet}/robot/{robot_id}/{leaf}``; ``robot_id`` may be ``"*"`` to subscribe."""
    return f"{PREFIX}/{fleet}/robot/{robot_id}/{leaf}"


def cmd_key(fleet: str, robot_id: int | str) -> str:
    """Velocity commands to robot ``robot_id``."""
    return f"{PREFIX}/{fleet}/robot/{robot_id}/{CMD}"


def state_key(fleet: str, robot_id: int | str) -> str:
    """State reports of robot ``robot_id`` (after the uplink model)."""
    return f"{PREFIX}/{fleet}/robot/{robot_id}/{STATE}"


def alive_key(fleet: str, robot_id: int | str) -> str:
    """Liveliness token of robot ``robot_id``'s agent."""
    return f"{PREFIX}/{fleet}/robot/{robot_id}/{ALIVE}"


def link_key(fleet: str, robot_id: int | str) -> str:
    """Batches of robot ``robot_id``'s link and firmware events (for the log)."""
    return f"{PREFIX}/{fleet}/robot/{robot_id}/{LINK}"


def truth_key(fleet: str, robot_id: int | str) -> str:
    """Ground-truth pose of robot ``robot_id``; never passes the link model."""
    return f"{PREFIX}/{fleet}/robot/{robot_id}/{TRUTH}"


def estop_key(fleet: str) -> str:
    """Emergency stop of every agent of the fleet (any payload)."""
    return f"{PREFIX}/{fleet}/{ESTOP}"


def controller_key(fleet: str, ctl: str) -> str:
    """Liveliness token of the controller ``ctl`` while it drives the fleet (``"*"`` to subscribe)."""
    return f"{PREFIX}/{fleet}/{CONTROLLER}/{ctl}"


def claim_key(fleet: str, ctl: str) -> str:
    """Liveliness token of the controller ``ctl`` while it claims the fleet, before it drives
    (``"*"`` to query). Below ``fleet/{fleet}/controller``, so one access-control rule covers
    both tokens, yet one chunk deeper than :func:`controller_key`: a watcher of
    ``fleet/{fleet}/controller/*`` (the agents) sees drivers only."""
    return f"{PREFIX}/{fleet}/{CONTROLLER}/{CLAIM}/{ctl}"


def ctl_of_key(key: str) -> str:
    """The controller id of a :func:`controller_key` or :func:`claim_key` (its last chunk)."""
    return key.rsplit("/", 1)[-1]


# ------------------------------------------------------------------ messages


class Command(NamedTuple):
    """A velocity command, controller -> agent.

    Attributes
    ----------
    seq : int
        Per-robot sequence number, +1 per command, >= 0.
    stamp : float
        Send time on the sender's clock [s].
    v : float
        Requested translational velocity [m/s].
    w : float
        Requested rotational velocity [rad/s], counter-clockwise positive.
    ctl : str or None
        The sending controller's id (its Zenoh session id); None: an anonymous controller (a
        command without the field).
    """

    seq: int
    stamp: float
    v: float
    w: float
    ctl: str | None = None


class State(NamedTuple):
    """A firmware state report, agent -> controller.

    Attributes
    ----------
    seq : int
        Per-robot report number, +1 per report, >= 0.
    stamp : float
        Report time on the agent's clock [s].
    x, y : float
        Odometric position, world frame [m].
    theta : float
        Odometric heading, world frame [rad], in (-pi, pi].
    v, w : float
        Velocities actually executed [m/s, rad/s].
    cmd_seq : int
        Sequence number of the command being executed, -1 if none.
    stopped : bool
        The watchdog or the e-stop holds the robot.
    ctl : str or None
        The controller the agent obeys (the ``ctl`` of the commands it executes); None before the
        first command, after a release, for an anonymous controller, or from an agent that does
        not report it.
    """

    seq: int
    stamp: float
    x: float
    y: float
    theta: float
    v: float
    w: float
    cmd_seq: int
    stopped: bool
    ctl: str | None = None


class Truth(NamedTuple):
    """Ground truth at a report time (for the log only; never through the link).

    Attributes
    ----------
    stamp : float
        Report time [s].
    x, y, theta : float
        True pose, world frame [m, m, rad in (-pi, pi]].
    v, w : float
        Executed velocities [m/s, rad/s].
    """

    stamp: float
    x: float
    y: float
    theta: float
    v: float
    w: float


#: The kind of a :class:`TruthRows` sample: in process only (on the wire each robot's truth is
#: its own ``truth`` message).
TRUTHS = "truths"


class TruthRows:
    """The :class:`Truth` of every robot reporting at one instant, as columns: what an agent
    group hands an in-process transport (a virtual-time run), where one object per robot and
    report was the largest share of the run's message handling. A consumer that takes the
    columns (the summary's aligner) reads them; any other gets the robots' own messages
    (:meth:`messages`, :func:`fleet.net.samples.expand_rows`), the same values a robot's report
    carries.

    ``keys[i]`` is the truth key of robot ``robot_ids[i]``; ``x``, ``y``, ``theta`` (wrapped),
    ``v``, ``w`` are (n,) arrays with entry ``i`` for that robot.
    """

    __slots__ = ("robot_ids", "keys", "stamp", "x", "y", "theta", "v", "w")

    def __init__(self, robot_ids: list[int], keys: list[str], stamp: float, x, y, theta, v, w) -> None:
        self.robot_ids, self.keys, self.stamp = robot_ids, keys, stamp
        self.x, self.y, self.theta, self.v, self.w = x, y, theta, v, w

    def __len__(self) -> int:
        return len(self.robot_ids)

    def messages(self) -> list[tuple[int, str, Truth]]:
        """``(robot_id, key, Truth)`` of each robot, in order."""
        stamp = self.stamp
        return [(rid, key, Truth(stamp, x, y, th, v, w)) for rid, key, x, y, th, v, w in zip(
            self.robot_ids, self.keys, self.x.tolist(), self.y.tolist(), self.theta.tolist(), self.v.tolist(),
            self.w.tolist())]


#: The kind of a :class:`StateRows` sample: in process only.
STATES = "states"


class StateRows:
    """State reports of several robots published at one instant (a report instant's, on links
    that delay them alike): what an agent group hands an in-process transport in place of one
    sample per robot (see :class:`TruthRows`). ``keys``, ``states``: each robot's state key and
    :class:`State`, in publication order (a robot's duplicate copies each in its place)."""

    __slots__ = ("robot_ids", "keys", "states")

    def __init__(self, robot_ids: list[int], keys: list[str], states: list[State]) -> None:
        self.robot_ids, self.keys, self.states = robot_ids, keys, states

    def __len__(self) -> int:
        return len(self.robot_ids)

    def messages(self) -> list[tuple[int, str, State]]:
        """``(robot_id, key, State)`` of each report, in order."""
        return list(zip(self.robot_ids, self.keys, self.states))


#: The per-robot kind of each in-process rows kind.
ROWS_OF = {TRUTHS: TRUTH, STATES: STATE}


class LinkRows:
    """One robot's link batch as its agent keeps it: each event a row ``(event, t, seq, delay)``
    (``delay`` None where the event has none) -- what :class:`fleet.log.accounting.LinkAccount`
    counts -- and, for the few events with more fields (``reason``, ``ctl``), those fields by row
    index in ``extras``. In process it travels as it is, where a map per event was built and then
    turned into a row again; read like a decoded batch (``batch["events"]``) it gives the maps
    the wire carries (:func:`encode_link_batch`)."""

    __slots__ = ("robot", "stamp", "rows", "extras")

    def __init__(self, robot: int, stamp: float, rows: list[LinkEventRow],
                 extras: dict[int, dict[str, Any]] | None = None) -> None:
        self.robot, self.stamp, self.rows, self.extras = robot, stamp, rows, extras

    def events(self) -> list[dict[str, Any]]:
        """The events as maps, fields in the wire's order: ``t``, ``event``, ``seq``, then
        ``delay`` or the event's own."""
        extras = self.extras or {}
        out = []
        for i, (name, t, seq, delay) in enumerate(self.rows):
            event = {"t": t, "event": name, "seq": seq}
            if delay is not None:
                event["delay"] = delay
            extra = extras.get(i)
            if extra:
                event.update(extra)
            out.append(event)
        return out

    def __getitem__(self, name: str) -> Any:
        if name == "events":
            return self.events()
        if name == "robot":
            return self.robot
        if name == "stamp":
            return self.stamp
        raise KeyError(name)


def link_rows_of(batch: Any) -> list[LinkEventRow]:
    """The ``(event, t, seq, delay)`` rows of a link batch held in process: a :class:`LinkRows`'
    own, or those of a decoded map's events (:func:`event_rows`)."""
    if type(batch) is LinkRows:
        return batch.rows
    return event_rows(batch["events"])


# ------------------------------------------------------------------ codecs

_packb = msgpack.packb
_unpackb = msgpack.unpackb
_isfinite = math.isfinite
_LARGEST = sys.float_info.max
_MSGSPEC_PACK = msgspec.msgpack.Encoder().encode


def _pack(obj: Any) -> bytes:
    """msgpack bytes of a message map: msgspec's encoder (a state in 0.3 us against 1.4 for
    msgpack-python, which builds a packer per call), whose bytes are msgpack-python's for every
    value a message holds (ints, floats, strings, bools, nil, lists and maps: tested); what it
    refuses (a numpy scalar, an int past 64 bits) goes to msgpack-python, which packs or
    refuses it as before."""
    try:
        return _MSGSPEC_PACK(obj)
    except (TypeError, OverflowError):
        return _packb(obj)

# ------------------------------------------------------------------ the typed fast path
#
# msgspec decodes a well-formed payload straight into typed fields, its constraints the checks
# below (finite numbers, velocity bounds, sequence ranges, ctl lengths; a bool is not an int, an
# int is accepted for a float): a state in a third of the time of msgpack and the checks in Python.
# It accepts only what the checked decoders accept, with the same values; anything it refuses goes
# through them, so a bad payload's WireError names its fault as before. One difference, by design:
# it skips the fields it does not know without decoding them (an invalid UTF-8 string there is
# not an error).
_FLOAT = Annotated[float, msgspec.Meta(ge=-_LARGEST, le=_LARGEST)]
_SPEED = Annotated[float, msgspec.Meta(ge=-MAX_SPEED, le=MAX_SPEED)]
_SEQ = Annotated[int, msgspec.Meta(ge=0, le=MAX_SEQ)]
_SEQ_OR_NONE = Annotated[int, msgspec.Meta(ge=-1, le=MAX_SEQ)]
_CTL = Annotated[str, msgspec.Meta(min_length=1, max_length=MAX_CTL_LEN)]


class _CommandMap(msgspec.Struct):
    seq: _SEQ
    stamp: _FLOAT
    v: _SPEED
    w: _SPEED
    ctl: _CTL | None = None


class _TruthMap(msgspec.Struct):
    stamp: _FLOAT
    x: _FLOAT
    y: _FLOAT
    theta: _FLOAT
    v: _SPEED
    w: _SPEED


class _StateMap(_TruthMap):  # a truth's fields and these (a map's fields come in any order)
    seq: _SEQ
    cmd_seq: _SEQ_OR_NONE
    stopped: bool
    ctl: _CTL | None = None


class _LinkEventMap(msgspec.Struct, forbid_unknown_fields=True, omit_defaults=True):
    # the fields of fleet.log.layout.LINK_EVENT_SCHEMA: an event with another goes through the
    # checked decoder, which keeps it; to_builtins leaves out what an event does not have
    t: _FLOAT
    event: str
    seq: _SEQ_OR_NONE
    delay: _FLOAT = None  # absent: None; present, it must be a finite number (nil is refused)
    reason: str = None
    ctl: str | None = None


class _LinkBatchMap(msgspec.Struct):
    robot: _SEQ
    stamp: _FLOAT
    events: list[_LinkEventMap]


_FAST_COMMAND = msgspec.msgpack.Decoder(_CommandMap).decode
_FAST_STATE = msgspec.msgpack.Decoder(_StateMap).decode
_FAST_TRUTH = msgspec.msgpack.Decoder(_TruthMap).decode
_FAST_LINK = msgspec.msgpack.Decoder(_LinkBatchMap).decode
_FAST_REFUSED = (msgspec.DecodeError, TypeError)  # ValidationError is a DecodeError
_to_builtins = msgspec.to_builtins


def _map(payload: Any, what: str) -> dict:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError(f"{what}: payload must be bytes, got {type(payload).__name__}")
    try:
        obj = _unpackb(payload, raw=False)
    except Exception as exc:  # msgpack raises several types; all mean "not msgpack"
        raise WireError(f"{what}: not msgpack ({type(exc).__name__}: {exc})") from None
    if type(obj) is not dict:
        raise WireError(f"{what}: not a msgpack map (got {type(obj).__name__})")
    return obj


def _get(obj: dict, key: str, what: str) -> Any:
    try:
        return obj[key]
    except KeyError:
        raise WireError(f"{what}: missing field {key!r}") from None


def _int(obj: dict, key: str, what: str, minimum: int) -> int:
    value = obj.get(key)
    if type(value) is int and minimum <= value <= MAX_SEQ:  # the common case, checked in one go
        return value
    value = _get(obj, key, what)
    if type(value) is not int:
        raise WireError(f"{what}.{key}: must be an int, got {type(value).__name__}")
    if value < minimum:
        raise WireError(f"{what}.{key}: must be >= {minimum}, got {value}")
    raise WireError(f"{what}.{key}: {value} does not fit a signed 64-bit int")


def _float(obj: dict, key: str, what: str, bound: float = _LARGEST) -> float:
    value = obj.get(key)
    if type(value) is float and -bound <= value <= bound:  # finite and in range (NaN fails both)
        return value
    value = _get(obj, key, what)
    kind = type(value)
    if kind is not float:
        if kind is not int:
            raise WireError(f"{what}.{key}: must be a number, got {kind.__name__}")
        value = float(value) if abs(value) < 1e300 else math.inf
    if not _isfinite(value):
        raise WireError(f"{what}.{key}: must be finite, got {value!r}")
    if abs(value) > bound:
        raise WireError(f"{what}.{key}: magnitude {value!r} exceeds {bound:g}")
    return value


def _bool(obj: dict, key: str, what: str) -> bool:
    value = _get(obj, key, what)
    if type(value) is not bool:
        raise WireError(f"{what}.{key}: must be a bool, got {type(value).__name__}")
    return value


def _ctl(obj: dict, what: str) -> str | None:
    """The optional ``ctl`` field: absent or nil -> None, else a string of 1..MAX_CTL_LEN chars."""
    value = obj.get("ctl")
    if value is None or (type(value) is str and 0 < len(value) <= MAX_CTL_LEN):
        return value
    if type(value) is not str:
        raise WireError(f"{what}.ctl: must be a string or nil, got {type(value).__name__}")
    raise WireError(f"{what}.ctl: must be 1 to {MAX_CTL_LEN} characters, got {len(value)}")


def encode_command(cmd: Command) -> bytes:
    """msgpack map ``{seq, stamp, v, w}``, and ``ctl`` when the command has one (an anonymous
    command's bytes are those of the original protocol)."""
    obj = {"seq": int(cmd.seq), "stamp": float(cmd.stamp), "v": float(cmd.v), "w": float(cmd.w)}
    if cmd.ctl is not None:
        obj["ctl"] = cmd.ctl
    return _pack(obj)


_CMD_KEYS = (b"\xa5stamp", b"\xa1v\xcb", b"\xa1w\xcb", b"\xa3ctl")


def encode_commands(seqs: Any, stamp: float, v: Any, w: Any, ctl: str | None = None) -> list[bytes]:
    """:func:`encode_command` of ``Command(seqs[k], stamp, v[k], w[k], ctl)`` for every k, the
    same bytes: a tick's commands share their stamp, controller and (but for a restarted
    robot) seq, so they are laid out as rows of one byte array, v and w written as big-endian
    doubles in one conversion each, instead of one msgpack call per robot."""
    seqs = np.asarray(seqs, np.int64)
    n = seqs.size
    if n == 0:
        return []
    first = int(seqs[0])
    if np.count_nonzero(seqs != first):  # robots on different seqs: one by one
        return [encode_command(Command(q, stamp, vk, wk, ctl)) for q, vk, wk in
                zip(seqs.tolist(), np.asarray(v, float).tolist(), np.asarray(w, float).tolist())]
    head = (b"\x84" if ctl is None else b"\x85") + b"\xa3seq" + _packb(first) + _CMD_KEYS[0] + _packb(float(stamp))
    head += _CMD_KEYS[1]
    tail = b"" if ctl is None else _CMD_KEYS[3] + _packb(ctl)
    h, m = len(head), len(_CMD_KEYS[2])
    width = h + 8 + m + 8 + len(tail)
    rows = np.empty((n, width), np.uint8)
    rows[:, :h] = np.frombuffer(head, np.uint8)
    rows[:, h:h + 8] = np.asarray(v, ">f8").reshape(n, 1).view(np.uint8)
    rows[:, h + 8:h + 8 + m] = np.frombuffer(_CMD_KEYS[2], np.uint8)
    rows[:, h + 8 + m:h + 16 + m] = np.asarray(w, ">f8").reshape(n, 1).view(np.uint8)
    if tail:
        rows[:, h + 16 + m:] = np.frombuffer(tail, np.uint8)
    buf = rows.tobytes()
    return [buf[i:i + width] for i in range(0, n * width, width)]


def command_fields(payload: bytes) -> tuple[int, float, float, float]:
    """``(seq, stamp, v, w)`` of a valid command payload (what :func:`decode_command` checks,
    without building the object: a log reader's path); raises :class:`WireError` otherwise."""
    try:
        m = _FAST_COMMAND(payload)
    except _FAST_REFUSED:
        return _checked_command(payload)[:4]
    return m.seq, m.stamp, m.v, m.w


def decode_command(payload: bytes) -> Command:
    """Parse a command payload; raises :class:`WireError` if it is not a valid command."""
    try:
        m = _FAST_COMMAND(payload)
    except _FAST_REFUSED:
        return _checked_command(payload)
    return Command(m.seq, m.stamp, m.v, m.w, m.ctl)


def _checked_command(payload: bytes) -> Command:
    """:func:`decode_command` field by field: the error names the first field at fault (and the
    typed path is tested against it)."""
    obj = _map(payload, "cmd")
    return Command(_int(obj, "seq", "cmd", 0), _float(obj, "stamp", "cmd"), _float(obj, "v", "cmd", MAX_SPEED),
                   _float(obj, "w", "cmd", MAX_SPEED), _ctl(obj, "cmd"))


def encode_state(state: State) -> bytes:
    """msgpack map ``{seq, stamp, x, y, theta, v, w, cmd_seq, stopped, ctl}`` (``ctl`` nil when
    the agent obeys no known controller)."""
    return _pack({
        "seq": int(state.seq), "stamp": float(state.stamp), "x": float(state.x),
        "y": float(state.y), "theta": float(state.theta), "v": float(state.v),
        "w": float(state.w), "cmd_seq": int(state.cmd_seq), "stopped": bool(state.stopped),
        "ctl": state.ctl,
    })


def decode_state(payload: bytes) -> State:
    """Parse a state payload; raises :class:`WireError` if it is not a valid state."""
    try:
        m = _FAST_STATE(payload)
    except _FAST_REFUSED:
        return _checked_state(payload)
    return State(m.seq, m.stamp, m.x, m.y, m.theta, m.v, m.w, m.cmd_seq, m.stopped, m.ctl)


def _checked_state(payload: bytes) -> State:
    """:func:`decode_state` field by field (see :func:`_checked_command`)."""
    obj = _map(payload, "state")
    return State(
        _int(obj, "seq", "state", 0),
        _float(obj, "stamp", "state"),
        _float(obj, "x", "state"),
        _float(obj, "y", "state"),
        _float(obj, "theta", "state"),
        _float(obj, "v", "state", MAX_SPEED),
        _float(obj, "w", "state", MAX_SPEED),
        _int(obj, "cmd_seq", "state", -1),
        _bool(obj, "stopped", "state"),
        _ctl(obj, "state"),
    )


def encode_truth(truth: Truth) -> bytes:
    """msgpack map ``{stamp, x, y, theta, v, w}``."""
    return _pack({"stamp": float(truth.stamp), "x": float(truth.x), "y": float(truth.y),
                   "theta": float(truth.theta), "v": float(truth.v), "w": float(truth.w)})


def truth_fields(payload: bytes) -> tuple[float, float, float, float, float, float]:
    """``(stamp, x, y, theta, v, w)`` of a valid truth payload (the checks of
    :func:`decode_truth`, without the object); raises :class:`WireError` otherwise."""
    try:
        m = _FAST_TRUTH(payload)
    except _FAST_REFUSED:
        return _checked_truth(payload)
    return m.stamp, m.x, m.y, m.theta, m.v, m.w


def _checked_truth(payload: bytes) -> tuple[float, float, float, float, float, float]:
    """:func:`truth_fields` field by field (see :func:`_checked_command`)."""
    obj = _map(payload, "truth")
    return (_float(obj, "stamp", "truth"), _float(obj, "x", "truth"), _float(obj, "y", "truth"),
            _float(obj, "theta", "truth"), _float(obj, "v", "truth", MAX_SPEED), _float(obj, "w", "truth", MAX_SPEED))


def decode_truth(payload: bytes) -> Truth:
    """Parse a truth payload; raises :class:`WireError` if invalid."""
    return Truth(*truth_fields(payload))


def encode_link_batch(robot_id: int, stamp: float, events: list[dict[str, Any]]) -> bytes:
    """msgpack map ``{robot, stamp, events}``; each event a map (see :data:`fleet.log.layout.LINK_EVENT_SCHEMA`)."""
    return _pack({"robot": int(robot_id), "stamp": float(stamp), "events": events})


def decode_link_batch(payload: bytes) -> dict[str, Any]:
    """Parse a link batch; checks the envelope and each event's ``t``, ``event`` and ``seq``.

    Returns
    -------
    dict
        ``{"robot": int, "stamp": float, "events": [dict, ...]}`` (an event's fields as sent; a
        nil ``ctl`` may be left out, which ``get`` reads alike).
    """
    try:
        batch = _FAST_LINK(payload)
    except _FAST_REFUSED:
        return _checked_link_batch(payload)
    return {"robot": batch.robot, "stamp": batch.stamp, "events": _to_builtins(batch.events)}


def _checked_link_batch(payload: bytes) -> dict[str, Any]:
    """:func:`decode_link_batch` field by field (see :func:`_checked_command`); keeps every
    field of every event."""
    obj = _map(payload, "link")
    robot = _int(obj, "robot", "link", 0)
    stamp = _float(obj, "stamp", "link")
    events = _get(obj, "events", "link")
    if type(events) is not list:
        raise WireError(f"link.events: must be a list, got {type(events).__name__}")
    largest = _LARGEST
    for k, ev in enumerate(events):
        # the common case checked in one expression (subscripts: a fifth cheaper than get() per
        # field), the message built only on error
        try:
            t, name, seq = ev["t"], ev["event"], ev["seq"]
            delay = ev.get("delay", 0.0)
        except (KeyError, TypeError, AttributeError, IndexError):
            pass
        else:
            if (type(t) is float and type(name) is str and type(seq) is int and type(delay) is float
                    and -largest <= t <= largest and -1 <= seq <= MAX_SEQ and -largest <= delay <= largest):
                continue
        where = f"link.events[{k}]"
        if type(ev) is not dict:
            raise WireError(f"{where}: must be a map, got {type(ev).__name__}")
        _float(ev, "t", where)
        if type(_get(ev, "event", where)) is not str:
            raise WireError(f"{where}.event: must be a string")
        _int(ev, "seq", where, -1)
        if "delay" in ev:
            _float(ev, "delay", where)
    return {"robot": robot, "stamp": stamp, "events": events}


#: One link event as the link accounting reads it: (event, t, seq, delay or None).
LinkEventRow = tuple[str, float, int, float | None]


def link_event_rows(payload: bytes) -> list[LinkEventRow]:
    """``(event, t, seq, delay)`` of each event of a valid link batch (``delay`` None where the
    event has none), what :class:`fleet.log.accounting.LinkAccount` counts, without building a map
    per event: a log reader's path. The checks of :func:`decode_link_batch`; raises
    :class:`WireError` for what it refuses."""
    try:
        batch = _FAST_LINK(payload)
    except _FAST_REFUSED:
        return event_rows(_checked_link_batch(payload)["events"])
    return [(ev.event, ev.t, ev.seq, ev.delay) for ev in batch.events]


def event_rows(events: Iterable[Any]) -> list[LinkEventRow]:
    """The rows of :func:`link_event_rows` from decoded events (maps)."""
    return [(ev["event"], ev["t"], ev["seq"], ev.get("delay")) for ev in events]


#: Longest time an agent keeps a robot's routine link events for their batch [s]
#: (robot_agent.core: a batch goes out with a report once this passed since the previous one,
#: or at once for an event that is not routine).
LINK_BATCH_PERIOD_S = 0.5

#: Event names in link batches (see robot_agent.core for when each is emitted).
LINK_EVENTS = (
    "rejected", "dropped", "delayed", "delivered", "executed", "stale", "duplicate",
    "estopped", "watchdog", "estop", "state_dropped", "state_delayed", "foreign", "released",
)

def encode_message(kind: str, message: Any) -> bytes:
    """The payload of an agent's decoded message of ``kind`` (``state``, ``truth``, ``link``):
    what its publisher puts on the wire, and what an in-process transport encodes only when some
    consumer asks for the bytes (a log, a live view)."""
    if kind == STATE:
        return encode_state(message)
    if kind == TRUTH:
        return encode_truth(message)
    if kind == LINK:
        return encode_link_batch(message["robot"], message["stamp"], message["events"])
    raise ValueError(f"no encoder for {kind!r} messages")


def truth_rows(payloads: Iterable[bytes]) -> list[tuple[float, float, float, float]]:
    """(stamp, x, y, theta) of every valid truth payload, in order; invalid ones are skipped."""
    rows = []
    for payload in payloads:
        try:
            rows.append(truth_fields(payload)[:4])
        except WireError:
            continue
    return rows


def link_events(payloads: Iterable[bytes]) -> list[dict[str, Any]]:
    """Every event of the valid link-batch payloads, in order; invalid batches are skipped."""
    events: list[dict[str, Any]] = []
    for payload in payloads:
        try:
            events.extend(decode_link_batch(payload)["events"])
        except WireError:
            continue
    return events
