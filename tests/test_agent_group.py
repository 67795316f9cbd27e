"""Groups of robots stepped as arrays: a robot behaves the same whatever group it is in.

The firmware model, the link models and the agent core each run over arrays of robots; the
element-wise arithmetic must not depend on how many robots share an array, so a robot of a group
of five produces exactly (bit for bit) the messages it produces alone.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from emulator import firmware as fw
from emulator.firmware import FirmwareArrays, FirmwareParams
from emulator.link import LinkGroup, LinkModel, LinkParams, NetworkParams
from emulator.seeding import DOWNLINK, ODOMETRY, make_rng
from fleet.net import wire
from robot_agent.core import AgentCore

AMIGO = FirmwareParams()
NOISY = {"downlink": {"delay_ms": 80, "jitter_ms": 70, "loss": 0.1, "duplicate": 0.1},
         "uplink": {"delay_ms": 20, "jitter_ms": 15, "loss": 0.1, "duplicate": 0.05}, "seed": 8,
         "robots": {3: {"downlink": {"distribution": "pareto", "delay_ms": 30, "jitter_ms": 20}}}}
IDS = [1, 2, 3, 4, 5]
STARTS = {1: 0.0, 2: 0.013, 3: 0.05, 4: 0.05, 5: 0.097}  # report phases, two robots sharing one


def cmd(seq, t, v, w) -> bytes:
    return wire.encode_command(wire.Command(seq, t, v, w))


def agent(ids, firmware=AMIGO):
    down, up = NetworkParams.from_config(NOISY).link_groups(ids)
    poses = [[0.3 * r, -0.2 * r, 0.1 * r] for r in ids]
    rngs = [make_rng(8, r, ODOMETRY) for r in ids] if firmware.noisy else None
    return AgentCore("g", ids, poses, firmware, down, up, [STARTS[r] for r in ids], rngs)


def drive(core, t_end=8.0):
    """Commands to every robot of the core at 10 Hz (robot r: its own velocities), estop at 7 s;
    returns every published message per robot."""
    out = {rid: [] for rid in core.robot_ids}
    for k in range(int(t_end * 10)):
        t = 0.1 * k + 0.021
        core.on_commands(t, [(r, cmd(k, t, 0.1 * r * math.sin(0.3 * k), 0.5 * math.cos(0.1 * k * r)), None)
                             for r in core.robot_ids])
        if k == 70:
            core.on_estop(t + 0.004)
        for rid, kind, payload, _ in core.advance(t + 0.05):
            out[rid].append((kind, payload))
    for rid, kind, payload, _ in core.advance(t_end + 1.0):
        out[rid].append((kind, payload))
    return out


def test_a_robot_of_a_group_publishes_what_it_publishes_alone():
    noisy = replace(AMIGO, odom_noise_v=0.02, odom_noise_w=0.02)
    group = drive(agent(IDS, noisy))
    for rid in IDS:
        alone = drive(agent([rid], noisy))[rid]
        assert alone == group[rid], rid
    batches = [wire.decode_link_batch(p)["events"] for rid in IDS for k, p in group[rid] if k == "link"]
    names = {e["event"] for batch in batches for e in batch}  # the scenario exercised every path
    assert {"dropped", "duplicate", "stale", "estop", "estopped", "state_dropped"} <= names


@pytest.mark.parametrize("network", ["noisy", "perfect"])
def test_in_process_rows_are_the_robots_own_messages(network):
    """An in-process transport gets each report instant's truths as one TruthRows, and the states
    published at one instant as one StateRows: expanded, they are exactly the messages the robots
    publish one by one (each truth before its robot's link batch), and the truths are each
    robot's own."""
    def run(encode):
        core, out = (agent(IDS) if network == "noisy" else together(IDS, {})), []
        for k in range(40):
            t = 0.1 * k + 0.021
            core.on_commands(t, [(r, cmd(k, t, 0.1 * r, 1.2 + 0.3 * math.cos(0.2 * k * r)), None) for r in core.robot_ids])
            out.extend(core.advance(t + 0.05, encode=encode))
        return out

    published = [(rid, kind, payload) for rid, kind, payload, _ in run(True)]
    in_process, rows = [], {wire.TRUTHS: 0, wire.STATES: 0}
    for rid, kind, _, message in run(False):
        if kind in wire.ROWS_OF:
            rows[kind] += 1
            single = wire.ROWS_OF[kind]
            in_process.extend((r, single, wire.encode_message(single, m)) for r, _, m in message.messages())
            assert [key for _, key, _ in message.messages()] == [wire.robot_key("g", r, single) for r in message.robot_ids]
        else:
            assert kind != wire.TRUTH  # no truth travels alone
            in_process.append((rid, kind, wire.encode_message(kind, message)))
    assert in_process == published
    # the truths are each robot's own: without odometry noise a state reports its true pose
    truths = {(rid, m.stamp): m for rid, kind, p in published if kind == wire.TRUTH for m in [wire.decode_truth(p)]}
    states = [(rid, wire.decode_state(p)) for rid, kind, p in published if kind == wire.STATE]
    assert len(states) > 150 and np.ptp([m.theta for m in truths.values()]) > 6.0  # headings wrapped
    for rid, st in states:
        assert truths[rid, st.stamp] == wire.Truth(st.stamp, st.x, st.y, st.theta, st.v, st.w)
    if network == "noisy":
        # reports up to 3.971 s: 40 for the robots starting by 0.05 s, 39 for robot 5 (0.097 s)
        assert rows[wire.TRUTHS] > 40 and len(truths) == 4 * 40 + 39
    else:  # one report instant for the group: its truths and its states, together
        assert rows == {wire.TRUTHS: 40, wire.STATES: 40} and len(states) == len(truths) == 5 * 40


def together(ids, network):
    down, up = NetworkParams.from_config(network).link_groups(ids)
    return AgentCore("g", ids, [[0.3 * r, -0.2 * r, 0.1 * r] for r in ids], AMIGO, down, up, [0.0] * len(ids))


def landing(network, ts):
    """When a command sent at ``ts`` reaches the firmware on a downlink without jitter."""
    probe = NetworkParams.from_config(network).link_groups([1])[0]
    return float(probe.transmit_all(np.array([0]), ts)[0][0])


def sent_to_land_at(network, target):
    """A send time whose command lands at exactly ``target`` on a downlink without jitter."""
    ts = target - (landing(network, target) - target)
    for _ in range(16):
        if landing(network, ts) == target:
            return ts
        ts = float(np.nextafter(ts, math.inf if landing(network, ts) < target else -math.inf))
    raise AssertionError("no send time lands there")


def drive_instants(core, network):
    """Every robot's commands landing at one instant (a tick's), through each of the firmware's
    verdicts: controller "a" at 10 Hz (twice in two calls at one instant); "b" beside it for the
    even ids (two controllers in one instant); "a"'s token gone and back; a repeated and an
    older seq; a silence long enough for the watchdog, then a new controller "c" (numbering from
    1) whose first commands land at the very instant the watchdog expires; an e-stop, then more
    commands."""
    out = {rid: [] for rid in core.robot_ids}
    seq, ctl, t = 0, "a", 0.0
    for k in range(60):
        if 20 <= k < 45:
            continue  # silence: every watchdog trips
        t = 0.1 * k + 0.021
        if k == 45:
            seq, ctl = 0, "c"
            t = sent_to_land_at(network, landing(network, 0.1 * 19 + 0.021) + AMIGO.watchdog_s)
        if k not in (15, 16):
            seq += 1
        s = seq - 3 if k == 16 else seq
        arrived = [(r, wire.encode_command(wire.Command(s, t, 0.1 * r, 0.2 * math.cos(k + r), ctl)), None)
                   for r in core.robot_ids]
        if k in (5, 6):
            arrived += [(r, wire.encode_command(wire.Command(seq, t, 0.3, -0.3, "b")), None)
                        for r in core.robot_ids if r % 2 == 0]
        if k == 10:
            core.on_controller_gone(t - 0.01, "a")
        if k == 12:
            core.on_controller_alive(t - 0.01, "a")
        if k == 50:
            core.on_estop(t - 0.01)
        if k in (7, 8):  # a tick's commands in two calls at one instant: they land together all the same
            core.on_commands(t, [a for a in arrived if a[0] % 2])
            arrived = [a for a in arrived if not a[0] % 2]
        core.on_commands(t, arrived)
        for rid, kind, payload, _ in core.advance(t + 0.05):
            out[rid].append((kind, payload))
    for rid, kind, payload, _ in core.advance(t + 3.0):
        out[rid].append((kind, payload))
    return out


@pytest.mark.parametrize("network", [None, {"downlink": {"duplicate": 0.3}, "seed": 3}, {"downlink": {"delay_ms": 30}}],
                         ids=["perfect", "duplicates", "delayed"])
def test_commands_landing_together_get_the_verdicts_they_get_one_by_one(network):
    """A tick's commands reach a group's firmware at one instant and are judged together
    (AgentCore._deliver_all); a robot alone gets each of them by itself, one by one. Zero-delay
    duplicates put one robot twice into an instant; with a delay, commands land exactly when the
    watchdog expires."""
    group = drive_instants(together(IDS, network), network)
    names = set()
    for rid in IDS:
        alone = drive_instants(together([rid], network), network)[rid]
        assert alone == group[rid], rid
        names |= {e["event"] for k, p in group[rid] if k == "link" for e in wire.decode_link_batch(p)["events"]}
    assert {"executed", "foreign", "duplicate", "stale", "watchdog", "released", "estopped"} <= names


def test_firmware_rows_are_independent_of_their_neighbours():
    rng = np.random.default_rng(4)
    n = 7
    s = FirmwareArrays.at_rest(rng.uniform(-1, 1, (n, 3)), 0.0)
    t_changes = np.sort(rng.uniform(0.0, 2.5, (n, 3)), axis=1)
    t_changes[2, 1:] = np.inf  # a row with one command only
    seqs = np.tile(np.arange(1, 4), (n, 1))
    v, w = rng.uniform(-1, 1, (n, 3)), rng.uniform(-6, 6, (n, 3))
    together = fw.integrate(AMIGO, s, t_changes, seqs, v, w, 5.0)
    for k in range(n):
        alone = fw.integrate(AMIGO, s.take([k]), t_changes[[k]], seqs[[k]], v[[k]], w[[k]], 5.0)
        assert together.row(k) == alone.row(0), k
    # and one robot through the one-robot functions lands on the same state
    one = fw.initial_state([s.x[0], s.y[0], s.theta[0]], 0.0)
    for j in range(3):
        one, _ = fw.receive_command(AMIGO, one, float(t_changes[0, j]), int(seqs[0, j]), float(v[0, j]), float(w[0, j]))
    one = fw.advance(AMIGO, one, 5.0)
    fields = ("x", "y", "theta", "v", "w")
    assert tuple(getattr(one, f) for f in fields) == tuple(float(getattr(together, f)[0]) for f in fields)



def _bits(s: FirmwareArrays, k: int) -> list[bytes]:
    """Row k of every field, to the bit (a -0.0 is not a 0.0 here)."""
    return [np.asarray(getattr(s, f))[k].tobytes() for f in fw._FIELDS]


@pytest.mark.parametrize("noisy", [False, True])
def test_rows_dropped_from_a_large_replay_end_where_they_end_alone(monkeypatch, noisy):
    """A replay of many rows drops those already at their time from its loop: each row still
    ends bit for bit where it ends alone, odometry noise drawn from its own stream included."""
    params = replace(AMIGO, odom_noise_v=0.02, odom_noise_w=0.01) if noisy else AMIGO
    rng = np.random.default_rng(11)
    n = 2 * fw.COMPACT_MIN_ROWS
    poses = rng.uniform(-1, 1, (n, 3))
    poses[::7, :2] = -0.0  # robots at their time from the start (below), on a coordinate of -0.0: it stays
    s = FirmwareArrays.at_rest(poses, 0.0)
    s = replace(s, v=rng.uniform(-0.5, 0.5, n), w=rng.uniform(-2, 2, n))
    t_changes = np.sort(rng.uniform(0.0, 0.4, (n, 2)), axis=1)
    t_changes[::3, 1] = np.inf
    seqs = np.tile(np.arange(1, 3), (n, 1))
    v, w = rng.uniform(-0.7, 0.7, (n, 2)), rng.uniform(-5, 5, (n, 2))
    t_end = rng.uniform(0.0, 3.0, n)
    t_end[::7] = 0.0  # at their time from the start
    dropped = []
    keep_final = fw._keep_final
    monkeypatch.setattr(fw, "_keep_final", lambda done, into, *a: dropped.append(into) or keep_final(done, into, *a))

    def streams(rows):
        return [make_rng(5, int(k), ODOMETRY) for k in rows] if noisy else None

    together = fw.integrate(params, s, t_changes, seqs, v, w, t_end, streams(range(n)))
    assert len(dropped) > 2  # rows left the loop more than once (and the last ones at its end)
    for k in range(n):
        alone = fw.integrate(params, s.take([k]), t_changes[[k]], seqs[[k]], v[[k]], w[[k]], t_end[[k]], streams([k]))
        assert _bits(together, k) == _bits(alone, 0), k

def test_a_link_draws_the_same_sequence_in_any_group():
    params = [LinkParams(delay_ms=30, jitter_ms=20, loss=0.2, duplicate=0.3),
              LinkParams(delay_ms=10, jitter_ms=5, loss_model="gilbert_elliott", loss=0.1, r=0.3),
              LinkParams(delay_ms=40, jitter_ms=25, distribution="pareto", loss=0.05)]
    group = LinkGroup(params, [make_rng(1, k, DOWNLINK) for k in range(3)])
    alone = [LinkModel(p, make_rng(1, k, DOWNLINK)) for k, p in enumerate(params)]
    rng = np.random.default_rng(0)
    for step in range(3000):
        rows = np.flatnonzero(rng.random(3) < 0.7)  # who sends now varies
        first, second = group.transmit_all(rows, 0.01 * step)
        for i, k in enumerate(rows.tolist()):
            expected = alone[k].transmit(0.01 * step)
            got = [x for x in (first[i], second[i]) if x != math.inf]
            assert got == expected, (step, k)


class _RecordingCore:
    """The shell interface of a core, recording what the loop hands it."""

    robot_ids = (1, 2, 3)

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def on_commands(self, t, arrived):
        self.calls.append(("commands", t, [rid for rid, _, _ in arrived]))

    def on_estop(self, t):
        self.calls.append(("estop", t))

    def advance(self, t, encode=True):
        return []

    def next_event_time(self):
        return math.inf


def test_agent_loop_hands_a_burst_of_commands_to_the_core_at_once():
    """One wait's commands go to the core in one call at the last one's receive time; a robot's
    second command, or an e-stop, closes the group so arrival order is kept."""
    from fleet.net.samples import Received
    from robot_agent.cli import TAG_CMD, TAG_ESTOP, AgentLoop

    core = _RecordingCore()
    loop = AgentLoop(session=None, fleet_id="f", core=core)
    arrivals = [(TAG_CMD, 1, 10.0), (TAG_CMD, 2, 10.001), (TAG_CMD, 3, 10.002), (TAG_CMD, 2, 10.003),
                (TAG_CMD, 1, 10.004), (TAG_ESTOP, None, 10.005), (TAG_CMD, 3, 10.006), (TAG_CMD, 9, 10.007)]
    for tag, rid, t in arrivals:
        key = wire.cmd_key("f", rid) if tag == TAG_CMD else wire.estop_key("f")
        loop.queue.put(Received(tag, key, t, b"payload"))
    loop.step(0.0)
    assert core.calls == [("commands", 10.002, [1, 2, 3]), ("commands", 10.004, [2, 1]), ("estop", 10.005),
                          ("commands", 10.006, [3])]  # robot 9 is not this agent's: ignored
