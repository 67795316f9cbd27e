"""AgentCore: downlink -> firmware -> uplink with explicit time (here a group of one robot;
tests/test_agent_group.py checks groups)."""

from __future__ import annotations

import math
from dataclasses import replace

import msgpack
import numpy as np
import pytest
from numpy.testing import assert_allclose

from emulator.firmware import FirmwareParams
from emulator.link import NetworkParams
from emulator.seeding import ODOMETRY, make_rng
from fleet.net import wire
from robot_agent.core import COUNTERS, LINK_BATCH_PERIOD_S, AgentCore

AMIGO = FirmwareParams()
T0 = 100.0


class One:
    """An AgentCore of one robot, with that robot's views (counters, firmware state)."""

    def __init__(self, network=None, robot_id=1, firmware=AMIGO, pose=(0.5, -0.5, 0.25), start=T0, odom_rng=None):
        down, up = NetworkParams.from_config(network).link_groups([robot_id])
        self.rid = robot_id
        self.core = AgentCore("lab", [robot_id], [pose], firmware, down, up, start,
                              odom_rngs=None if odom_rng is None else [odom_rng])

    def on_command(self, t, payload):
        self.core.on_command(t, self.rid, payload)

    def on_estop(self, t):
        self.core.on_estop(t)

    def advance(self, t):
        return [(kind, payload) for _, kind, payload, _ in self.core.advance(t)]

    def next_event_time(self):
        return self.core.next_event_time()

    @property
    def now(self):
        return self.core.now

    @property
    def counters(self):
        return self.core.counters(self.rid)

    @property
    def firmware_state(self):
        return self.core.firmware_state(self.rid)


def core(network=None, **kw) -> One:
    return One(network, **kw)


def cmd(seq, t, v=0.3, w=0.1) -> bytes:
    return wire.encode_command(wire.Command(seq, t, v, w))


def split(messages):
    out = {"state": [], "truth": [], "link": []}
    for kind, payload in messages:
        out[kind].append(payload)
    return out


def events(messages):
    return [ev for p in split(messages)["link"] for ev in wire.decode_link_batch(p)["events"]]


def drive(agent, commands, t_end, step=0.1):
    """Send ``(t, payload)`` commands in order, calling advance every ``step`` and at each."""
    out = []
    i = 0
    t = agent.now
    while t <= t_end + 1e-12:
        while i < len(commands) and commands[i][0] <= t:
            out += agent.advance(commands[i][0])
            agent.on_command(*commands[i])
            out += agent.advance(commands[i][0])
            i += 1
        out += agent.advance(t)
        t += step
    return out + agent.advance(t_end)


def test_perfect_link_executes_at_receive_time():
    agent = core()
    out = agent.advance(T0 + 0.5)
    agent.on_command(T0 + 0.53, cmd(0, T0 + 0.5))
    out += agent.advance(T0 + 0.53)
    s = agent.firmware_state
    assert s.cmd_seq == 0 and s.last_cmd_t == T0 + 0.53 and s.target_v == 0.3
    out += agent.advance(T0 + 1.0)
    evs = [(e["event"], e["t"]) for e in events(out) if e["event"] not in ("state_delayed",)]
    assert evs == [("delayed", T0 + 0.53), ("delivered", T0 + 0.53), ("executed", T0 + 0.53)]
    delayed = [e for e in events(out) if e["event"] == "delayed"]
    assert delayed[0]["delay"] == 0.0
    c = agent.counters
    assert (c["received"], c["delivered"], c["executed"], c["dropped"], c["rejected"]) == (1, 1, 1, 0, 0)


def test_downlink_delay_executes_late():
    agent = core({"downlink": {"delay_ms": 300}})
    ref = core()
    commands = [(T0 + 0.05 + 0.1 * k, cmd(k, T0 + 0.1 * k, 0.3, 0.5)) for k in range(20)]
    out = drive(agent, commands, T0 + 3.0, step=0.01)
    shifted = [(t + 0.3, p) for t, p in commands]
    drive(ref, shifted, T0 + 3.0, step=0.01)
    executed = [e["t"] for e in events(out) if e["event"] == "executed"]
    assert_allclose(executed, [t + 0.3 for t, _ in commands], rtol=0, atol=1e-12)
    states = [wire.decode_state(p) for p in split(out)["state"]]
    for s in states:  # before the first delivery nothing is executed
        assert (s.cmd_seq == -1) == (s.stamp < T0 + 0.35 - 1e-9)
    a, b = agent.firmware_state, ref.firmware_state
    assert_allclose([a.x, a.y, a.theta, a.v], [b.x, b.y, b.theta, b.v], rtol=0, atol=1e-12)


def test_loss_forty_percent_executes_about_sixty():
    agent = core({"downlink": {"loss": 0.4}, "seed": 3})
    n = 3000
    for k in range(n):
        t = T0 + 0.1 * k
        agent.on_command(t, cmd(k, t))
        agent.advance(t)
    c = agent.counters
    assert c["received"] == n and c["dropped"] + c["delivered"] == n
    assert c["executed"] == c["delivered"]  # no reordering without jitter: nothing stale
    assert abs(c["executed"] / n - 0.6) <= 3 * math.sqrt(0.6 * 0.4 / n)


def test_reports_every_100_ms_with_increasing_seq():
    agent = core()
    out = drive(agent, [], T0 + 10.0, step=0.037)
    states = [wire.decode_state(p) for p in split(out)["state"]]
    assert [s.seq for s in states] == list(range(101))
    assert_allclose([s.stamp for s in states], T0 + 0.1 * np.arange(101), rtol=0, atol=1e-9)
    truths = [wire.decode_truth(p) for p in split(out)["truth"]]
    assert [t.stamp for t in truths] == [s.stamp for s in states]
    assert len(split(out)["link"]) == 101  # no command comes: each report's batch goes out at once
    assert agent.counters["reports_sent"] == 101 == agent.counters["reports_published"]
    assert_allclose([states[0].x, states[0].y, states[0].theta], [0.5, -0.5, 0.25], rtol=0, atol=0)


def test_routine_link_events_are_batched_while_commands_flow():
    """Commands at 10 Hz: one batch every LINK_BATCH_PERIOD_S, every event in exactly one batch
    and none older than the period when it goes out; when the commands stop, the next report's
    batch reports the last ones; an e-stop goes out with the next report."""
    agent = core()
    commands = [(T0 + 0.05 + 0.1 * k, cmd(k, T0 + 0.05 + 0.1 * k)) for k in range(50)]  # to T0 + 4.95 s
    out = drive(agent, commands, T0 + 5.35, step=0.01)
    batches = [wire.decode_link_batch(p) for p in split(out)["link"]]
    stamps = np.array([b["stamp"] for b in batches])
    assert_allclose(stamps[:10], T0 + LINK_BATCH_PERIOD_S * np.arange(10), rtol=0, atol=1e-9)
    assert stamps[10] == pytest.approx(T0 + 5.0) and stamps[11] == pytest.approx(T0 + 5.1)  # quiet from 5.0 on
    for b in batches:
        assert all(b["stamp"] - LINK_BATCH_PERIOD_S < ev["t"] <= b["stamp"] + 1e-9 for ev in b["events"])
    evs = events(out)
    assert [ev["seq"] for ev in evs if ev["event"] == "delayed"] == list(range(50))  # the last one included
    assert [ev["seq"] for ev in evs if ev["event"] == "state_delayed"] == list(range(54))
    # an e-stop is not routine: it goes out at once, even while commands flow
    agent = core()
    out = drive(agent, commands[:10], T0 + 1.02, step=0.01)
    n = len(split(out)["link"])
    agent.on_estop(T0 + 1.03)
    out = agent.advance(T0 + 1.03)
    assert "estop" in [ev["event"] for ev in events(out)] and n == 3  # T0, T0 + 0.5, T0 + 1.0


def test_uplink_delay_and_loss_apply_to_state_only():
    agent = core({"uplink": {"delay_ms": 50, "loss": 0.3}, "seed": 2})
    out = agent.advance(T0)
    assert [k for k, _ in out] == ["truth", "link"]  # the state is still on its way
    published = []
    for k in range(1, 2001):
        published += [(agent.now, p) for kind, p in agent.advance(T0 + 0.01 * k) if kind == "state"]
    c = agent.counters
    in_flight = c["reports_sent"] - c["reports_published"] - c["reports_dropped"]
    assert c["reports_sent"] == 201 and in_flight in (0, 1)  # the T0 + 20 s report may be pending
    assert abs(c["reports_dropped"] / 201 - 0.3) < 3 * math.sqrt(0.3 * 0.7 / 201)
    for when, payload in published:
        assert_allclose(when - wire.decode_state(payload).stamp, 0.05, rtol=0, atol=0.01 + 1e-9)


def test_malformed_payloads_rejected_and_robot_does_not_move():
    agent = core()
    rng = np.random.default_rng(0)
    bad = [rng.bytes(int(rng.integers(0, 40))) for _ in range(500)]
    bad += [msgpack.packb({"seq": k, "stamp": 0.0, "v": math.nan, "w": 0.0}) for k in range(250)]
    bad += [msgpack.packb({"seq": -k - 1, "stamp": 0.0, "v": 0.5, "w": 0.0}) for k in range(125)]
    bad += [msgpack.packb([k, 0.0, 0.5, 0.1]) for k in range(125)]
    assert len(bad) == 1000
    out = []
    for k, payload in enumerate(bad):
        t = T0 + 0.005 * k
        agent.on_command(t, payload)
        out += agent.advance(t)
    out += agent.advance(T0 + 10.0)
    c = agent.counters
    assert c["received"] == 1000 and c["rejected"] == 1000
    assert c["delivered"] == c["executed"] == 0
    s = agent.firmware_state
    assert (s.x, s.y, s.theta, s.v, s.w, s.cmd_seq) == (0.5, -0.5, 0.25, 0.0, 0.0, -1)
    rejected = [e for e in events(out) if e["event"] == "rejected"]
    assert len(rejected) == 1000 and all(e["reason"].startswith("cmd") for e in rejected)
    assert {wire.decode_state(p).cmd_seq for p in split(out)["state"]} == {-1}


def test_watchdog_event_and_revival():
    agent = core()
    agent.on_command(T0, cmd(0, T0))
    out = agent.advance(T0 + 2.05)
    assert agent.next_event_time() == pytest.approx(T0 + 2.1, abs=1e-9)
    wd = [e for e in events(out) if e["event"] == "watchdog"]
    assert len(wd) == 1 and wd[0]["t"] == T0 + 2.0 and agent.counters["watchdog_stops"] == 1
    assert wire.decode_state(split(out)["state"][-1]).stopped
    agent.on_command(T0 + 3.0, cmd(1, T0 + 3.0))
    out = agent.advance(T0 + 3.1)
    assert not wire.decode_state(split(out)["state"][-1]).stopped


def test_next_event_time():
    agent = core({"downlink": {"delay_ms": 30}})
    assert agent.next_event_time() == T0
    agent.advance(T0)
    assert agent.next_event_time() == pytest.approx(T0 + 0.1, abs=1e-12)
    agent.on_command(T0 + 0.01, cmd(0, T0))
    assert agent.next_event_time() == pytest.approx(T0 + 0.04, abs=1e-12)
    agent.advance(T0 + 0.04)
    assert agent.firmware_state.cmd_seq == 0
    assert agent.next_event_time() == pytest.approx(T0 + 0.1, abs=1e-12)
    quiet = core()
    quiet.advance(T0 + 1.95)
    assert quiet.next_event_time() == pytest.approx(T0 + 2.0, abs=1e-12)  # watchdog before report


def test_estop_latches_without_the_link():
    agent = core({"downlink": {"loss": 1.0}})  # nothing gets through the downlink...
    ok = core()
    ok.on_command(T0, cmd(0, T0, 0.5, 0.0))
    ok.advance(T0 + 1.0)
    ok.on_estop(T0 + 1.0)  # ...but the e-stop does, at once
    s = ok.firmware_state
    assert s.estopped and s.v == 0.0
    now = split(ok.advance(T0 + 1.0))  # an extra report, off the grid, says so at once
    extra = wire.decode_state(now["state"][-1])
    assert extra.stopped and extra.stamp == T0 + 1.0 and extra.seq == 11 and extra.v == 0.0
    assert "estop" in [e["event"] for e in wire.decode_link_batch(now["link"][-1])["events"]]
    assert ok.next_event_time() == pytest.approx(T0 + 1.1, abs=1e-9)  # the grid is unchanged
    pose = (s.x, s.y)
    for k in range(1, 20):
        ok.on_command(T0 + 1.0 + 0.1 * k, cmd(k, 0.0, 0.5, 0.0))
    out = ok.advance(T0 + 5.0)
    assert [wire.decode_state(p).seq for p in split(out)["state"]] == list(range(12, 52))
    assert (ok.firmware_state.x, ok.firmware_state.y) == pose
    assert ok.counters["estopped"] == 19 and ok.counters["executed"] == 1
    assert all(wire.decode_state(p).stopped for p in split(out)["state"])
    assert [e["event"] for e in events(out)].count("estopped") == 19
    agent.on_estop(T0)
    assert agent.firmware_state.estopped


def _scenario(network, step):
    agent = core(network, firmware=replace(AMIGO, odom_noise_v=0.01, odom_noise_w=0.01),
                 odom_rng=make_rng(9, 1, ODOMETRY))
    commands = [(T0 + 0.1 * k + 0.003, cmd(k, T0 + 0.1 * k, 0.4, math.sin(0.2 * k))) for k in range(100)]
    return drive(agent, commands, T0 + 12.0, step=step), agent


NOISY_NET = {"downlink": {"delay_ms": 50, "jitter_ms": 40, "loss": 0.1, "duplicate": 0.05},
             "uplink": {"delay_ms": 20, "jitter_ms": 15, "loss": 0.1, "duplicate": 0.05}, "seed": 5}


def test_deterministic_for_a_seed():
    a, agent_a = _scenario(NOISY_NET, 0.05)
    b, _ = _scenario(NOISY_NET, 0.05)
    c, _ = _scenario({**NOISY_NET, "seed": 6}, 0.05)
    assert a == b and a != c
    ca = agent_a.counters
    assert ca["stale"] > 0 and ca["duplicate"] > 0 and ca["dropped"] > 0  # jitter reorders
    assert set(ca) == set(COUNTERS)


def test_independent_of_how_often_advance_is_called():
    coarse, ac = _scenario(NOISY_NET, 0.1)
    fine, af = _scenario(NOISY_NET, 0.0071)
    assert coarse == fine  # same messages, same order
    assert ac.firmware_state == af.firmware_state


def test_an_event_that_is_not_routine_goes_out_with_the_next_report():
    """Over a noisy link (stale and duplicate copies) with a malformed command and a watchdog
    stop at the end: every event outside ROUTINE_EVENTS is in the batch of the first report after
    it (within one report period), while routine ones may wait for their batch period."""
    from robot_agent.core import ROUTINE_EVENTS

    agent = core(NOISY_NET)
    commands = [(T0 + 0.1 * k + 0.003, cmd(k, T0 + 0.1 * k, 0.4, 0.1)) for k in range(100)]
    commands.insert(50, (T0 + 5.0, b"\x93garbage"))
    out = drive(agent, commands, T0 + 12.0, step=0.05)
    batches = [wire.decode_link_batch(p) for p in split(out)["link"]]
    notable = [(b["stamp"], ev) for b in batches for ev in b["events"] if ev["event"] not in ROUTINE_EVENTS]
    kinds = {ev["event"] for _, ev in notable}
    assert {"stale", "duplicate", "rejected", "watchdog", "released"} <= kinds
    assert all(0.0 <= stamp - ev["t"] < AMIGO.report_period_s + 1e-9 for stamp, ev in notable)
    waited = [stamp - ev["t"] for b in batches for stamp, ev in [(b["stamp"], e) for e in b["events"]]
              if ev["event"] in ROUTINE_EVENTS]
    assert max(waited) > 2 * AMIGO.report_period_s  # the routine ones did wait


def test_time_going_back_is_clamped_and_noise_needs_rng():
    agent = core()
    agent.advance(T0 + 1.0)
    agent.on_command(T0 + 0.5, cmd(0, T0))  # arrived "before" the last advance: taken as now
    agent.advance(T0 + 1.0)
    assert agent.firmware_state.last_cmd_t == T0 + 1.0
    with pytest.raises(ValueError, match="odom_rngs"):
        core(firmware=replace(AMIGO, odom_noise_v=0.01))


# ------------------------------------------------------------------ one controller at a time

A, B = "a" * 32, "b" * 32  # two controllers' ids


def ccmd(seq, t, ctl, v=0.3, w=0.1) -> bytes:
    return wire.encode_command(wire.Command(seq, t, v, w, ctl))


def verdicts(out, kinds=("executed", "stale", "duplicate", "foreign", "released")):
    return [(e["event"], e["seq"], e.get("ctl")) for e in events(out) if e["event"] in kinds]


def test_latched_to_the_first_controller_foreign_commands_never_execute():
    """A's first command latches the robot; B's commands, newer seqs and all, are foreign: counted,
    logged with B's id, not executed, and they do not hold off the watchdog. States say A."""
    agent = core()
    out = []
    for k in range(10):  # A at 10 Hz for 1 s; B's higher seqs interleaved
        t = T0 + 0.1 * k
        agent.on_command(t, ccmd(k + 1, t, A))
        agent.on_command(t + 0.01, ccmd(100 + k, t + 0.01, B, v=-0.3))
        out += agent.advance(t + 0.05)
    out += agent.advance(T0 + 1.0)
    assert [v for v in verdicts(out) if v[0] == "executed"] == [("executed", k + 1, None) for k in range(10)]
    assert [v for v in verdicts(out) if v[0] == "foreign"] == [("foreign", 100 + k, B) for k in range(10)]
    c = agent.counters
    assert (c["executed"], c["foreign"], c["stale"]) == (10, 10, 0)
    assert agent.firmware_state.target_v == 0.3  # never B's -0.3
    states = [wire.decode_state(p) for p in split(out)["state"]]
    assert {s.ctl for s in states} == {A} and states[-1].cmd_seq == 10  # the first report follows the first command
    # B alone keeps sending: the watchdog still stops the robot 2 s after A's last command ...
    out = []
    for k in range(19):
        t = T0 + 1.0 + 0.1 * k
        agent.on_command(t, ccmd(200 + k, t, B))
        out += agent.advance(t)
    out += agent.advance(T0 + 2.9 + 0.05)
    assert [e["t"] for e in events(out) if e["event"] == "watchdog"] == [pytest.approx(T0 + 0.9 + 2.0)]
    # ... which releases the robot: B's next command latches it and runs (judged afresh)
    assert ("released", 10, A) in verdicts(out)
    agent.on_command(T0 + 3.0, ccmd(219, T0 + 3.0, B, v=-0.2))
    out = agent.advance(T0 + 3.2)
    assert ("executed", 219, None) in verdicts(out) and agent.firmware_state.target_v == -0.2
    assert wire.decode_state(split(out)["state"][-1]).ctl == B


def test_a_gone_controller_releases_its_robots_and_its_late_commands_are_foreign():
    agent = core({"downlink": {"delay_ms": 50}})
    agent.on_command(T0, ccmd(1, T0, A))
    agent.advance(T0 + 0.1)
    agent.on_command(T0 + 0.1, ccmd(2, T0 + 0.1, A))  # in flight when A's token goes
    agent.core.on_controller_gone(T0 + 0.12, A)
    agent.on_command(T0 + 0.13, ccmd(1, T0 + 0.13, B, v=0.1))  # a new controller numbers from 1
    out = agent.advance(T0 + 0.3)
    assert verdicts(out) == [("released", 1, A), ("foreign", 2, A), ("executed", 1, None)]  # ctl: the state says
    released = [e for e in events(out) if e["event"] == "released"]
    assert released[0]["reason"] == "gone" and released[0]["t"] == T0 + 0.12
    # A's token back (a glitch): its commands may latch a free robot again, not a taken one
    agent.core.on_controller_alive(T0 + 0.3, A)
    agent.on_command(T0 + 0.3, ccmd(3, T0 + 0.3, A))
    assert verdicts(agent.advance(T0 + 0.5)) == [("foreign", 3, A)]
    assert agent.counters["released"] == 1 and agent.counters["foreign"] == 2


def test_commands_without_ctl_are_one_anonymous_controller():
    """The original protocol: an anonymous controller latches like any other (states say None)."""
    agent = core()
    agent.on_command(T0, cmd(1, T0))
    agent.on_command(T0 + 0.05, ccmd(5, T0 + 0.05, A))
    agent.on_command(T0 + 0.1, cmd(2, T0 + 0.1))
    out = agent.advance(T0 + 0.3)
    assert verdicts(out) == [("executed", 1, None), ("foreign", 5, A), ("executed", 2, None)]
    assert all(wire.decode_state(p).ctl is None for p in split(out)["state"])


def test_an_estopped_robot_latches_to_nobody():
    agent = core()
    agent.on_estop(T0)
    agent.on_command(T0 + 0.1, ccmd(1, T0 + 0.1, A))
    agent.on_command(T0 + 0.2, ccmd(1, T0 + 0.2, B))
    out = agent.advance(T0 + 0.3)
    assert [e["event"] for e in events(out) if e["event"] in ("estopped", "foreign")] == ["estopped", "estopped"]
    assert not agent.core.latch.latched.any()


def test_the_earliest_watchdog_deadline_is_kept_as_deadlines_move():
    """The group's earliest deadline (what next_event_time waits for), counted rather than
    searched at every delivery: after any sequence of moves, to earlier, equal, later or no
    deadline, from shared and distinct values, one robot or several at once, it is the minimum of
    the robots' deadlines."""
    rng = np.random.default_rng(7)
    n = 12
    down, up = NetworkParams.from_config(None).link_groups(list(range(1, n + 1)))
    group = AgentCore("lab", list(range(1, n + 1)), np.zeros((n, 3)), AMIGO, down, up, T0)
    values = [T0 + 2.0, T0 + 2.0, T0 + 2.1, T0 + 1.9, T0 + 3.0, math.inf]
    searched = 0
    for step in range(3000):
        k = int(rng.integers(n))
        value = values[int(rng.integers(len(values)))] if rng.random() < 0.7 else T0 + float(rng.random()) * 3
        if rng.random() < 0.3:  # a tick's robots moved to one deadline together (_deliver_all)
            group._set_deadlines(rng.choice(n, int(rng.integers(1, n + 1)), replace=False), value)
        else:
            group._set_deadline(k, value)
        if rng.random() < 0.5:  # asked now and then, as the event loop does
            searched += group._first_deadline is None
            assert group._next_deadline() == group._deadline.min(), step
    assert group._next_deadline() == group._deadline.min()
    assert 0 < searched < 600  # searched again only when the last robot at the minimum moved on
