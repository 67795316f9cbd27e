"""Wire protocol: keys, round trips, every rejection, fuzzing, schemas."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from fleet.errors import WireError
from fleet.net import wire
from fleet.net.wire import Command, State, Truth

CMD = {"seq": 3, "stamp": 1.5, "v": 0.2, "w": -0.1}
STATE = {"seq": 7, "stamp": 2.5, "x": 1.0, "y": -2.0, "theta": 3.0, "v": 0.1, "w": 0.2,
         "cmd_seq": 3, "stopped": False}
CTL = "b1fd5eae4c978b9cb524e01593dc02d3"  # a Zenoh session id


def pack(obj) -> bytes:
    return msgpack.packb(obj)


def test_keys_follow_the_contract():
    assert wire.cmd_key("lab", 3) == "fleet/lab/robot/3/cmd"
    assert wire.state_key("lab", 3) == "fleet/lab/robot/3/state"
    assert wire.alive_key("lab", 3) == "fleet/lab/robot/3/alive"
    assert wire.estop_key("lab") == "fleet/lab/estop"
    assert wire.link_key("lab", 3) == "fleet/lab/robot/3/link"
    assert wire.truth_key("lab", 3) == "fleet/lab/robot/3/truth"
    assert wire.state_key("lab", "*") == "fleet/lab/robot/*/state"
    assert wire.controller_key("lab", CTL) == f"fleet/lab/controller/{CTL}"
    assert wire.claim_key("lab", CTL) == f"fleet/lab/controller/claim/{CTL}"
    assert wire.ctl_of_key(wire.controller_key("lab", CTL)) == wire.ctl_of_key(wire.claim_key("lab", CTL)) == CTL



def test_command_round_trip():
    cmd = Command(12, 123.456, -0.75, 5.2)
    assert wire.decode_command(wire.encode_command(cmd)) == cmd
    assert msgpack.unpackb(wire.encode_command(cmd)) == {"seq": 12, "stamp": 123.456, "v": -0.75, "w": 5.2}


def test_state_round_trip():
    s = State(4, 0.4, 1.25, -0.5, -3.1, 0.3, -0.2, -1, True)
    assert wire.decode_state(wire.encode_state(s)) == s
    assert msgpack.unpackb(wire.encode_state(s))["ctl"] is None  # nil: obeys nobody yet
    assert set(msgpack.unpackb(wire.encode_state(s))) == set(STATE) | {"ctl"}
    s = State(4, 0.4, 1.25, -0.5, -3.1, 0.3, -0.2, 9, False, CTL)
    assert wire.decode_state(wire.encode_state(s)) == s


def test_ctl_is_optional_both_ways():
    """A command or state without ``ctl`` (the original protocol) decodes with ctl None; one with
    it round-trips; an anonymous command encodes to exactly the original four fields."""
    assert wire.decode_command(pack(CMD)) == Command(3, 1.5, 0.2, -0.1, None)
    assert wire.decode_command(pack({**CMD, "ctl": None})).ctl is None
    assert wire.decode_state(pack(STATE)).ctl is None
    cmd = Command(3, 1.5, 0.2, -0.1, CTL)
    assert wire.decode_command(wire.encode_command(cmd)) == cmd
    assert msgpack.unpackb(wire.encode_command(cmd)) == {**CMD, "ctl": CTL}
    assert wire.encode_command(Command(3, 1.5, 0.2, -0.1)) == pack(CMD)


@pytest.mark.parametrize("ctl", [1, 1.5, True, b"ab", ["a"], {"a": 1}, "", "x" * (wire.MAX_CTL_LEN + 1)])
def test_bad_ctl_is_rejected(ctl):
    with pytest.raises(WireError, match=r"cmd\.ctl"):
        wire.decode_command(pack({**CMD, "ctl": ctl}))
    with pytest.raises(WireError, match=r"cmd\.ctl"):
        wire.command_fields(pack({**CMD, "ctl": ctl}))
    with pytest.raises(WireError, match=r"state\.ctl"):
        wire.decode_state(pack({**STATE, "ctl": ctl}))


def test_truth_and_link_round_trip():
    tr = Truth(0.1, 1.0, 2.0, 0.5, 0.3, 0.0)
    assert wire.decode_truth(wire.encode_truth(tr)) == tr
    events = [{"t": 0.1, "event": "delayed", "seq": 3, "delay": 0.02},
              {"t": 0.12, "event": "rejected", "seq": -1, "reason": "not msgpack"}]
    batch = wire.decode_link_batch(wire.encode_link_batch(2, 0.2, events))
    assert batch == {"robot": 2, "stamp": 0.2, "events": events}


def test_ints_accepted_for_floats_extra_fields_ignored():
    cmd = wire.decode_command(pack({"seq": 0, "stamp": 2, "v": 1, "w": 0, "extra": [1, 2], "x": "y"}))
    assert cmd == Command(0, 2.0, 1.0, 0.0) and type(cmd.v) is float and type(cmd.stamp) is float
    assert wire.decode_state(pack({**STATE, "x": 1, "battery": 12.5})).x == 1.0


def _variants(base):
    out = []
    for key in base:
        out.append((f"missing {key}", {k: v for k, v in base.items() if k != key}))
    return out


CMD_BAD = _variants(CMD) + [
    ("bool seq", {**CMD, "seq": True}),
    ("float seq", {**CMD, "seq": 1.0}),
    ("negative seq", {**CMD, "seq": -1}),
    ("uint64 seq", {**CMD, "seq": 2**63}),
    ("string v", {**CMD, "v": "0.1"}),
    ("bool v", {**CMD, "v": False}),
    ("none w", {**CMD, "w": None}),
    ("nan v", {**CMD, "v": math.nan}),
    ("inf w", {**CMD, "w": math.inf}),
    ("-inf stamp", {**CMD, "stamp": -math.inf}),
    ("huge v", {**CMD, "v": 1e7}),
    ("huge w", {**CMD, "w": -2e6}),
    ("huge int v", {**CMD, "v": 10**7}),
    ("list", [3, 1.5, 0.2, -0.1]),
    ("int", 5),
    ("string", "cmd"),
    ("nil", None),
]

STATE_BAD = _variants(STATE) + [
    ("int stopped", {**STATE, "stopped": 0}),
    ("cmd_seq -2", {**STATE, "cmd_seq": -2}),
    ("bool cmd_seq", {**STATE, "cmd_seq": False}),
    ("nan x", {**STATE, "x": math.nan}),
    ("huge v", {**STATE, "v": 1e9}),
    ("negative seq", {**STATE, "seq": -3}),
]


@pytest.mark.parametrize("name, obj", CMD_BAD, ids=[n for n, _ in CMD_BAD])
def test_decode_command_rejects(name, obj):
    with pytest.raises(WireError, match="^cmd"):
        wire.decode_command(pack(obj))


@pytest.mark.parametrize("name, obj", STATE_BAD, ids=[n for n, _ in STATE_BAD])
def test_decode_state_rejects(name, obj):
    with pytest.raises(WireError, match="^state"):
        wire.decode_state(pack(obj))


@pytest.mark.parametrize("payload", [
    b"", b"\xc1", b"\x81", b"\xdd\xff\xff\xff\xff", pack(CMD) + b"\x00", b"\x91" * 2000 + b"\x00",
    "not bytes", None, 42,
])
def test_not_msgpack_is_rejected(payload):
    with pytest.raises(WireError):
        wire.decode_command(payload)
    with pytest.raises(WireError):
        wire.decode_state(payload)


def test_non_string_keys_and_bad_link_batches():
    with pytest.raises(WireError):
        wire.decode_command(msgpack.packb({1: 2, "seq": 0}))
    for bad in ({"robot": 1, "stamp": 0.0, "events": {}},
                {"robot": 1, "stamp": 0.0, "events": [1]},
                {"robot": 1, "stamp": 0.0, "events": [{"t": 0.0, "event": 3, "seq": 1}]},
                {"robot": 1, "stamp": 0.0, "events": [{"t": 0.0, "event": "x", "seq": 1, "delay": "a"}]},
                {"robot": 1, "stamp": 0.0}):
        with pytest.raises(WireError, match="^link"):
            wire.decode_link_batch(pack(bad))


def test_memoryview_and_bytearray_accepted():
    b = wire.encode_command(Command(1, 0.0, 0.0, 0.0))
    assert wire.decode_command(bytearray(b)) == wire.decode_command(memoryview(b))


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8) | st.binary(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=5),
    max_leaves=12,
)
field_values = st.sampled_from([0, 1, -1, 2**63 - 1, 2**64 - 1, 0.5, -1e7, math.nan, math.inf, True, None, "1", b"\x01"])


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64))
def test_fuzz_random_bytes(data):
    for decode in (wire.decode_command, wire.decode_state, wire.decode_truth, wire.decode_link_batch):
        try:
            decode(data)
        except WireError:
            pass


@settings(max_examples=300, deadline=None)
@given(msgpack_values)
def test_fuzz_random_msgpack(obj):
    data = msgpack.packb(obj)
    for decode in (wire.decode_command, wire.decode_state, wire.decode_truth, wire.decode_link_batch):
        try:
            decode(data)
        except WireError:
            pass


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(sorted(set(STATE) | set(CMD))), field_values, max_size=9),
       st.booleans())
def test_fuzz_near_valid_maps(over, as_state):
    base = STATE if as_state else CMD
    data = pack({**base, **over})
    decode = wire.decode_state if as_state else wire.decode_command
    try:
        msg = decode(data)
    except WireError:
        return
    # whatever is accepted is sane
    assert msg.seq >= 0 and all(math.isfinite(getattr(msg, k)) for k in ("stamp", "v", "w"))
    assert abs(msg.v) <= wire.MAX_SPEED and abs(msg.w) <= wire.MAX_SPEED


_JSON_TYPES = {"integer": int, "number": (int, float), "boolean": bool, "string": str, "array": list, "object": dict}


def _conforms(obj: dict, schema: dict) -> None:
    """Every required field is there and every field has its schema's type (bool is no number)."""
    assert set(schema["required"]) <= set(obj), (schema["title"], set(schema["required"]) - set(obj))
    for key, value in obj.items():
        kinds = schema["properties"][key]["type"]
        kinds = kinds if isinstance(kinds, list) else [kinds]
        if value is None:
            assert "null" in kinds, (schema["title"], key)
            continue
        kind = next((k for k in kinds if k != "null"), None)
        assert isinstance(value, _JSON_TYPES[kind]), (schema["title"], key, value)
        assert not (kind in ("integer", "number") and isinstance(value, bool)), (schema["title"], key)


def test_every_message_conforms_to_its_log_schema():
    from fleet.log import layout

    cmd = msgpack.unpackb(wire.encode_command(Command(3, 1.5, 0.2, -0.1, CTL)))
    state = msgpack.unpackb(wire.encode_state(State(4, 1.6, 1.0, 2.0, 0.5, 0.2, 0.1, 3, False)))
    _conforms(msgpack.unpackb(wire.encode_state(State(4, 1.6, 1.0, 2.0, 0.5, 0.2, 0.1, 3, False, CTL))),
              layout.STATE_SCHEMA)
    _conforms({"t": 1.5, "event": "foreign", "seq": 4, "ctl": CTL}, layout.LINK_EVENT_SCHEMA)
    truth = msgpack.unpackb(wire.encode_truth(Truth(1.6, 1.0, 2.0, 0.5, 0.2, 0.1)))
    batch = msgpack.unpackb(wire.encode_link_batch(2, 1.6, [{"t": 1.55, "event": "delayed", "seq": 3, "delay": 0.01}]))
    _conforms(cmd, layout.CMD_SCHEMA)
    _conforms(state, layout.STATE_SCHEMA)
    _conforms(truth, layout.TRUTH_SCHEMA)
    _conforms(batch, layout.LINK_BATCH_SCHEMA)
    _conforms(batch["events"][0], layout.LINK_EVENT_SCHEMA)
    # and the schemas are strict enough to catch a wrong message
    with pytest.raises(AssertionError):
        _conforms({**cmd, "seq": 1.5}, layout.CMD_SCHEMA)
    with pytest.raises(AssertionError):
        _conforms({k: v for k, v in state.items() if k != "cmd_seq"}, layout.STATE_SCHEMA)


def test_every_log_channel_has_a_schema():
    from fleet.log import layout

    channels = layout.run_channels("lab", [1, 2])
    assert len(channels) == 2 * 4 + 3  # cmd, state, link, truth per robot; estop, diagnostics, events
    assert all(ch.schema is not None and ch.schema["title"] == ch.schema_name for ch in channels)
    assert {ch.topic for ch in channels} >= {"fleet/lab/robot/1/cmd", "fleet/lab/estop", layout.EVENTS_TOPIC}



def test_units_survive_round_trip_exactly():
    s = State(0, 1e9 + 0.123456789, 1e-300, -0.0, math.pi, 0.75, -5.2, 0, False)
    out = wire.decode_state(wire.encode_state(s))
    assert_allclose([out.stamp, out.x, out.theta], [s.stamp, s.x, s.theta], rtol=0, atol=0)


@pytest.mark.parametrize("ctl", [None, "x", "a" * 32, "é" * 10, "b" * 64])
def test_a_ticks_commands_encode_as_one_array_to_the_same_bytes(ctl):
    rng = np.random.default_rng(7)
    for seq in (0, 5, 127, 128, 255, 256, 65535, 65536, 2**32, 2**40):
        v, w = rng.normal(size=6), rng.normal(size=6)
        v[0], w[1] = -0.0, 0.0
        got = wire.encode_commands(np.full(6, seq), 1234.5678, v, w, ctl)
        assert got == [wire.encode_command(wire.Command(seq, 1234.5678, float(a), float(b), ctl))
                       for a, b in zip(v, w)], seq
    # robots on different seqs (a restarted one) take the per-command path, same bytes
    seqs = np.array([3, 3, 1, 3, 300, 3])
    got = wire.encode_commands(seqs, 2.5, v, w, ctl)
    assert got == [wire.encode_command(wire.Command(int(q), 2.5, float(a), float(b), ctl))
                   for q, a, b in zip(seqs, v, w)]
    assert [wire.decode_command(p) for p in got][4] == wire.Command(300, 2.5, float(v[4]), float(w[4]), ctl)
    assert wire.encode_commands(np.zeros(0, np.int64), 1.0, [], [], ctl) == []


# ------------------------------------------------------------------ the typed fast path

def test_the_encoders_messages_take_the_typed_path():
    # what the agents and the controller send is decoded by msgspec, not by the field checks
    assert wire._FAST_COMMAND(wire.encode_command(Command(3, 1.5, 0.2, -0.1, CTL))).ctl == CTL
    assert wire._FAST_STATE(wire.encode_state(State(7, 2.5, 1.0, -2.0, 3.0, 0.1, 0.2, -1, True))).cmd_seq == -1
    assert wire._FAST_TRUTH(wire.encode_truth(Truth(1.0, 2.0, 3.0, 0.5, 0.1, 0.2))).theta == 0.5
    batch = wire.encode_link_batch(4, 1.0, [{"t": 1.0, "event": "delayed", "seq": 2, "delay": 0.02},
                                            {"t": 1.1, "event": "executed", "seq": 2}])
    assert [(e.event, e.delay) for e in wire._FAST_LINK(batch).events] == [("delayed", 0.02), ("executed", None)]


def _outcome(decode, data):
    try:
        return decode(data)
    except WireError:
        return WireError


def _same(a, b) -> bool:
    """Equal outcomes, floats compared as floats (an int accepted for a float is converted)."""
    if a is WireError or b is WireError:
        return a is b
    return len(a) == len(b) and all(
        (x != x and y != y) or (x == y and (type(x) is type(y) or {type(x), type(y)} <= {int, float}))
        for x, y in zip(a, b))


TRUTH = {"stamp": 2.5, "x": 1.0, "y": -2.0, "theta": 3.0, "v": 0.1, "w": 0.2}
near_values = field_values | st.sampled_from([CTL, "", "x" * 65, 1e308, -1e6, 1e6 + 1, 2**63, -(2**63)])


@settings(max_examples=600, deadline=None)
@given(st.sampled_from(["cmd", "state", "truth"]),
       st.dictionaries(st.sampled_from(sorted(set(STATE) | set(CMD) | {"ctl", "extra"})), near_values, max_size=6),
       st.sets(st.sampled_from(sorted(set(STATE) | {"ctl"})), max_size=2))
def test_the_typed_path_accepts_what_the_checks_accept_with_the_same_values(kind, over, missing):
    base, fast, checked = {
        "cmd": (CMD, wire.decode_command, wire._checked_command),
        "state": (STATE, wire.decode_state, wire._checked_state),
        "truth": (TRUTH, wire.truth_fields, wire._checked_truth),
    }[kind]
    obj = {k: v for k, v in {**base, **over}.items() if k not in missing}
    data = pack(obj)
    assert _same(_outcome(fast, data), _outcome(checked, data)), obj
    if kind == "cmd":
        assert _same(_outcome(wire.command_fields, data), _outcome(lambda d: wire._checked_command(d)[:4], data))


event_values = st.fixed_dictionaries(
    {"t": st.sampled_from([1.0, 2, math.nan, math.inf, True, None, "1"]),
     "event": st.sampled_from(["delayed", "delivered", "state_delayed", 3, None]),
     "seq": st.sampled_from([0, 5, -1, -2, 2**63, 1.0, True])},
    optional={"delay": st.sampled_from([0.02, 0, math.nan, None, "a", -1e308]),
              "reason": st.sampled_from(["watchdog", 1]), "ctl": st.sampled_from([CTL, None, 3]),
              "other": st.sampled_from([1, "x"])})


@settings(max_examples=600, deadline=None)
@given(st.lists(event_values | st.sampled_from([1, [], "x"]), max_size=4),
       st.sampled_from([1, -1, True, 2**63]), st.sampled_from([1.0, 3, math.nan, None]))
def test_link_rows_are_the_checked_batchs_events(events, robot, stamp):
    data = pack({"robot": robot, "stamp": stamp, "events": events})
    rows = _outcome(wire.link_event_rows, data)
    checked = _outcome(lambda d: wire.event_rows(wire._checked_link_batch(d)["events"]), data)
    assert (rows is WireError) == (checked is WireError), events
    if rows is not WireError:
        assert len(rows) == len(checked) and all(_same(a, b) for a, b in zip(rows, checked))
    # the maps: every field as the checked decoder keeps it (as get reads it: a nil ctl may be absent)
    batch, reference = _outcome(wire.decode_link_batch, data), _outcome(wire._checked_link_batch, data)
    assert (batch is WireError) == (reference is WireError)
    if batch is not WireError:
        assert (batch["robot"], batch["stamp"]) == (reference["robot"], reference["stamp"])
        for got, want in zip(batch["events"], reference["events"], strict=True):
            assert set(got) <= set(want) and all(want[k] is None for k in set(want) - set(got))
            assert _same([got.get(k) for k in want], [want[k] for k in want]), (got, want)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["stamp", "seq", "x"]), near_values, max_size=3) | msgpack_values)
def test_stamp_of_is_msgpacks_stamp(obj):
    from fleet.log import layout

    data = pack(obj)
    fast, checked = layout.stamp_of(data, -7.0), layout._checked_stamp_of(data, -7.0)
    assert fast == checked and type(fast) is type(checked)


def test_a_link_batch_keeps_every_field_of_its_events():
    events = [{"t": 1.0, "event": "rejected", "seq": -1, "reason": "bad payload"},
              {"t": 1.5, "event": "foreign", "seq": 4, "ctl": CTL},
              {"t": 2.0, "event": "released", "seq": 5, "ctl": None, "reason": "watchdog"},
              {"t": 2.5, "event": "delayed", "seq": 6, "delay": 0.03}]
    got = wire.decode_link_batch(wire.encode_link_batch(2, 3.0, events))
    assert got["events"][:2] == events[:2] and got["events"][3] == events[3]
    assert {**got["events"][2], "ctl": None} == events[2]  # a nil ctl may be left out: get reads it alike
    newer = [*events, {"t": 3.0, "event": "delivered", "seq": 6, "copies": 2}]  # a field of a newer agent
    assert wire.decode_link_batch(wire.encode_link_batch(2, 3.0, newer))["events"] == newer


def test_link_rows_are_the_batch_the_wire_carries():
    """An agent's link batch kept as rows (wire.LinkRows, in process): read as a map it is the
    batch its bytes carry, fields in the wire's order, and its rows are those the log's reader
    takes from the bytes."""
    rows = [("rejected", 1.0, -1, None), ("foreign", 1.5, 4, None), ("released", 2.0, 5, None),
            ("delayed", 2.5, 6, 0.03), ("delivered", 2.53, 6, None), ("executed", 2.53, 6, None)]
    extras = {0: {"reason": "bad payload"}, 1: {"ctl": CTL}, 2: {"ctl": None, "reason": "watchdog"}}
    batch = wire.LinkRows(2, 3.0, rows, extras)
    maps = [{"t": 1.0, "event": "rejected", "seq": -1, "reason": "bad payload"},
            {"t": 1.5, "event": "foreign", "seq": 4, "ctl": CTL},
            {"t": 2.0, "event": "released", "seq": 5, "ctl": None, "reason": "watchdog"},
            {"t": 2.5, "event": "delayed", "seq": 6, "delay": 0.03},
            {"t": 2.53, "event": "delivered", "seq": 6}, {"t": 2.53, "event": "executed", "seq": 6}]
    data = wire.encode_message(wire.LINK, batch)
    assert data == wire.encode_link_batch(2, 3.0, maps)
    assert [list(m) for m in batch["events"]] == [list(m) for m in maps]  # the keys' order too
    assert (batch["robot"], batch["stamp"]) == (2, 3.0)
    assert wire.link_rows_of(batch) == rows == wire.link_event_rows(data)
    assert wire.link_rows_of(wire.decode_link_batch(data)) == rows


def _packed_or_refused(pack, obj):
    try:
        return pack(obj)
    except (TypeError, OverflowError, ValueError) as exc:
        return type(exc)


@settings(max_examples=500, deadline=None)
@given(msgpack_values | st.dictionaries(st.text(max_size=6), msgpack_values, max_size=10)
       | st.integers(-(2**70), 2**70) | st.floats().map(np.float64) | st.lists(st.floats().map(np.float64), max_size=3))
def test_the_message_encoder_writes_msgpack_pythons_bytes(obj):
    """wire's encoder (msgspec, msgpack-python for what it refuses) gives msgpack-python's bytes
    for any value a message may hold, or refuses what msgpack-python refuses (numpy floats,
    which msgspec refuses, still pack as msgpack-python packs them)."""
    assert _packed_or_refused(wire._pack, obj) == _packed_or_refused(msgpack.packb, obj)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**63 - 1), st.floats(allow_nan=True, allow_infinity=True), st.floats(-2.0, 2.0),
       st.integers(-1, 2**63 - 1), st.booleans(), st.none() | st.text(max_size=40))
def test_encoded_messages_are_the_protocols_bytes(seq, stamp, v, cmd_seq, stopped, ctl):
    state = State(seq, stamp, 1.5, -2.0, 0.25, v, -v, cmd_seq, stopped, ctl)
    fields = {"seq": seq, "stamp": float(stamp), "x": 1.5, "y": -2.0, "theta": 0.25, "v": float(v), "w": float(-v),
              "cmd_seq": cmd_seq, "stopped": stopped, "ctl": ctl}
    assert wire.encode_state(state) == msgpack.packb(fields)
    truth = Truth(stamp, 1.5, -2.0, 0.25, v, -v)
    assert wire.encode_truth(truth) == msgpack.packb({"stamp": float(stamp), "x": 1.5, "y": -2.0, "theta": 0.25,
                                                      "v": float(v), "w": float(-v)})
    events = [{"t": float(stamp), "event": "delayed", "seq": cmd_seq, "delay": np.float64(v)},
              {"t": 1.0, "event": "released", "seq": -1, "ctl": ctl, "reason": "gone"}]
    assert wire.encode_link_batch(7, stamp, events) == msgpack.packb({"robot": 7, "stamp": float(stamp), "events": events})
    command = Command(seq, stamp, v, -v, ctl)
    expected = {"seq": seq, "stamp": float(stamp), "v": float(v), "w": float(-v)}
    if ctl is not None:
        expected["ctl"] = ctl
    assert wire.encode_command(command) == msgpack.packb(expected)
