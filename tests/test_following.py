"""Loop health: a robot that does not follow the controller (its newest state too old, or its
reports naming another controller), pure and in virtual time. The real processes (kill -STOP of
an agent) are in tests/test_exclusive.py.

The virtual-time runs are the control loop every run executes (``ControlLoop`` on a
``VirtualClock``), against in-memory agents whose states of one robot stop reaching the
controller between two times, as a frozen agent's do, or come back naming another controller.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from conftest import REPO

from fleet.config import load_config
from fleet.log.digest import RunDigest
from fleet.net import wire
from fleet.net.samples import LocalQueue
from fleet.run.core import ControllerCore
from fleet.run.loop import ControlLoop, LoopSettings
from fleet.run.protocol import (
    CHECK_SLACK_S,
    OVERLOADED,
    STALLED,
    START_PHASE,
    FleetMonitor,
    LoopHealth,
    not_following,
    overload_fault,
    tick_count,
)
from fleet.run.virtual import VIRTUAL_CTL, SimFleet, VirtualClock
from robot_agent.core import build_core, each_robot

IDS = (1, 2, 3)
EDGES = [[1, 2], [1, 3], [2, 3]]
PERFECT = {"downlink": {"delay_ms": 0, "jitter_ms": 0, "loss": 0.0},
           "uplink": {"delay_ms": 0, "jitter_ms": 0, "loss": 0.0}, "seed": 1}


# ------------------------------------------------------------------ pure


def test_not_following_is_a_state_too_old_or_another_controller():
    ages = np.array([0.1, 1.0, 1.0001, math.inf])
    assert not_following(ages, None, 1.0).tolist() == [False, False, True, True]
    foreign = np.array([True, False, False, False])
    assert not_following(ages, foreign, 1.0).tolist() == [True, False, True, True]



def test_a_controller_behind_its_samples_for_the_state_age_is_overloaded():
    """Behind for more than max_state_age_s: a fault naming the cause in one line; up to it (and
    a controller that keeps up: backlog 0), none."""
    assert overload_fault(0.0, 1.0, 1000) is None and overload_fault(1.0, 1.0, 1000) is None
    fault = overload_fault(1.04, 1.0, 1000)
    assert fault.reason == OVERLOADED == "overloaded"
    assert fault.message == ("the controller cannot keep up with the samples of 1000 robots: behind for 1.0 s "
                             "(runtime.max_state_age_s = 1 s); every robot stopped")
    assert "\n" not in fault.message
    assert overload_fault(3.9, 4.0, 3) is None and overload_fault(4.1, 4.0, 3).reason == OVERLOADED


def test_a_controller_behind_because_its_loop_did_not_run_is_stalled():
    """Behind for the state age because the loop did not look at its queues for most of it: the
    line says the loop stalled (not that the fleet is too big for it); looking every few
    ms but behind all the same is still an overload; under the limit, neither."""
    fault = overload_fault(1.04, 1.0, 100, stalled_s=0.95)
    assert fault.reason == STALLED == "stalled"
    assert fault.message == ("the controller's loop stalled for 0.9 s (no CPU for it, blocked, or one step that long): "
                             "the states of its 100 robots are 1.0 s old (runtime.max_state_age_s = 1 s); every robot "
                             "stopped")
    assert overload_fault(1.04, 1.0, 100, stalled_s=0.52).reason == STALLED
    assert overload_fault(1.04, 1.0, 100, stalled_s=0.51).reason == OVERLOADED
    assert overload_fault(0.99, 1.0, 100, stalled_s=0.99) is None

def test_loop_health_counts_stale_and_not_following_ticks():
    health = LoopHealth(IDS, 1.0, 0.1)
    stale, astray = health.update(np.array([0.1, 1.5, 0.2]), np.array([False, False, True]))
    assert stale.tolist() == [False, True, False] and astray.tolist() == [False, True, True]
    health.update(np.array([0.1, 0.1, 0.2]))
    summary = health.summary({3: 1})
    assert summary["2"] == {"stale_ticks": 1, "max_state_age_s": 1.5, "not_following_s": 0.1, "not_following": 0}
    assert summary["3"] == {"stale_ticks": 0, "max_state_age_s": 0.2, "not_following_s": 0.1, "not_following": 1}


def _monitor(policy: str) -> FleetMonitor:
    monitor = FleetMonitor(IDS, EDGES, policy, max_state_age_s=1.0)
    for rid in IDS:
        monitor.on_alive(0.0, rid, running=False)
        monitor.on_state(rid)
    return monitor


def test_stop_policy_a_stale_robot_is_a_fault_naming_it():
    monitor = _monitor("stop")
    ages = np.array([0.1, 1.02, 0.1])
    events, fault = monitor.following(10.0, not_following(ages, None, 1.0), ages, {})
    assert [(e.name, e.fields["robot"], e.fields["reason"]) for e in events] == [("not_following", 2, "state_age")]
    assert fault.reason == "not_following"
    assert fault.message == ("robot 2 not following: newest state 1.02 s old (runtime.max_state_age_s = 1 s); "
                             "every robot stopped")
    assert monitor.stale_edges() == [True, False, True]


def test_many_robots_not_following_make_one_short_line():
    """An agent of hundreds of robots that falls behind: the fault's line names them as id ranges,
    one clause per reason, not one clause per robot; every robot still has its own event."""
    ids = list(range(1, 301))
    monitor = FleetMonitor(ids, [(i, i + 1) for i in ids[:-1]], "stop", max_state_age_s=1.0)
    for rid in ids:
        monitor.on_alive(0.0, rid, running=False)
        monitor.on_state(rid)
    ages = np.full(300, 0.1)
    ages[100:200] = np.linspace(1.003, 1.014, 100)  # robots 101-200 behind
    ages[250:252] = np.nan  # 251, 252: nothing yet
    foreign = {290: "other"}
    mask = not_following(ages, np.array([rid in foreign for rid in ids]), 1.0)
    events, fault = monitor.following(10.0, mask, ages, foreign)
    assert len(events) == 103 and {e.fields["robot"] for e in events} == {*range(101, 201), 251, 252, 290}
    edges = {e.fields["robot"]: e.fields["edges"] for e in events}  # each robot's own edges, in the graph's order
    assert edges[101] == [[100, 101], [101, 102]] and edges[290] == [[289, 290], [290, 291]]
    assert fault.message == ("robots 101-200,251-252,290 not following (runtime.max_state_age_s = 1 s): "
                             "robots 101-200: newest states 1.00-1.01 s old; robots 251-252: no state received; "
                             "robot 290: reports show controller other, not this one; every robot stopped")


def test_continue_policy_flags_reports_of_another_controller_and_rejoins():
    monitor = _monitor("continue")
    ages = np.array([0.1, 0.1, 0.1])
    foreign = np.array([False, False, True])
    events, fault = monitor.following(10.0, not_following(ages, foreign, 1.0), ages, {3: "b" * 32})
    assert fault is None
    (event,) = events
    assert (event.name, event.fields["reason"], event.fields["ctl"], event.fields["policy"]) == (
        "not_following", "foreign_ctl", "b" * 32, "continue")
    assert event.fields["edges"] == [[1, 3], [2, 3]]
    assert monitor.following(10.1, not_following(ages, foreign, 1.0), ages, {3: "b" * 32}) == ([], None)  # once
    events, _ = monitor.following(12.5, not_following(ages, None, 1.0), ages, {})
    assert [(e.name, e.fields["robot"], e.fields["not_following_s"]) for e in events] == [("following", 3, 2.5)]
    assert monitor.stale_edges() == [False, False, False]


def test_a_lost_robot_is_agent_losts_and_a_rejoined_one_waits_for_its_first_state():
    monitor = _monitor("continue")
    monitor.following(1.0, np.array([False, True, False]), np.array([0.1, 1.1, 0.1]), {})
    monitor.on_gone(1.5, 2, running=True, state_age_s=1.6)
    # lost while not following: no "following" event when it leaves the not-following set
    assert monitor.following(1.6, np.array([False, True, False]), np.array([0.1, 1.7, 0.1]), {}) == ([], None)
    assert monitor.on_alive(2.0, 2, running=True)[0].name == "agent_rejoined"
    stale = np.array([False, True, False])
    assert monitor.following(2.1, stale, np.array([0.1, 2.2, 0.1]), {}) == ([], None)  # no state yet
    monitor.on_state(2)
    assert [e.name for e in monitor.following(2.2, stale, np.array([0.1, 2.3, 0.1]), {})[0]] == ["not_following"]


def test_next_check_is_when_the_oldest_following_state_passes_the_age():
    monitor = _monitor("stop")
    ages = np.array([0.3, 0.7, 5.0])
    mask = not_following(ages, None, 1.0)
    assert monitor.next_check(10.0, mask, ages) == pytest.approx(10.3 + CHECK_SLACK_S)
    assert monitor.next_check(10.0, np.ones(3, bool), ages) == math.inf


# ------------------------------------------------------------------ in virtual time


class Freezing(SimFleet):
    """In-memory agents, one robot's states lost between two times (a frozen agent: its token
    stays) or, with ``other``, reporting another controller then."""

    def __init__(self, fleet_id, agents, robot, t_freeze, t_thaw, other=None):
        super().__init__(fleet_id, agents)
        self.robot, self.t_freeze, self.t_thaw, self.other = robot, t_freeze, t_thaw, other
        self.last_delivered: dict[int, float] = {}

    def _deliver(self, outputs):
        t = self.clock.t
        kept = []
        for rid, kind, payload, message in each_robot(outputs):  # each robot's own, not a report instant's rows
            if rid == self.robot and kind == wire.STATE and self.t_freeze <= t < self.t_thaw:
                if self.other is None:
                    continue
                message = message._replace(ctl=self.other)
            if kind == wire.STATE:
                self.last_delivered[rid] = t
            kept.append((rid, kind, payload, message))
        super()._deliver(kept)


class Events:
    """A run sink that keeps the events and the commands (rid, seq, v, w), and hands everything
    to a digest."""

    def __init__(self, digest):
        self.digest, self.events, self.sent = digest, [], []

    def commands(self, stamp, sent):
        self.sent += [(rid, cmd.seq, cmd.v, cmd.w) for rid, _, _, cmd in sent]
        self.digest.commands(stamp, sent)

    def __getattr__(self, name):
        return getattr(self.digest, name)

    def event(self, t, name, **fields):
        self.events.append((t, name, fields))
        self.digest.event(t, name, **fields)

    def named(self, name):
        return [(t, f) for t, n, f in self.events if n == name]


def run(policy, t_freeze, t_thaw, other=None, duration=4.0, not_following=None, max_state_age_s=1.0):
    config = load_config(REPO / "configs" / "lab.yaml").with_overrides(network=PERFECT)
    agents = build_core(config, config.robot_ids, [0.0] * 3)
    world = Freezing(config.fleet_id, agents, 2, t_freeze, t_thaw, other)
    clock = VirtualClock(world, 0.0)
    sink = Events(RunDigest(config.fleet_id, config.control, config.controller.law, max_state_age_s))
    settings = LoopSettings(rate_hz=10.0, n_ticks=tick_count(duration, 10.0), startup_timeout_s=5.0,
                            start_delay_s=START_PHASE / 10.0, on_agent_loss=policy,
                            max_state_age_s=max_state_age_s, on_not_following=not_following)
    loop = ControlLoop(ControllerCore(config.control, None, VIRTUAL_CTL), settings, world, clock, sink, EDGES)
    outcome = loop.run()
    sink.event(clock.now(), "counters", **loop.counters())
    return outcome, sink, world, loop


def test_a_frozen_robot_is_noticed_max_state_age_after_its_last_state_and_stops_the_run():
    outcome, sink, world, loop = run("stop", t_freeze=1.5, t_thaw=math.inf)
    (t_nf, nf), = sink.named("not_following")
    # noticed between ticks, at the instant its newest state (the report at 1.4 s) passed the age
    assert world.last_delivered[2] == pytest.approx(1.4)
    assert t_nf == pytest.approx(1.4 + 1.0 + CHECK_SLACK_S, abs=1e-9)
    assert (nf["robot"], nf["reason"]) == (2, "state_age")
    assert outcome.fault is not None and outcome.reason == "not_following"
    assert "robot 2 not following" in outcome.fault.message
    (t_stop, stop), = sink.named("stop")
    assert stop["reason"] == "not_following" and stop["exit_code"] == 3 and t_stop == t_nf
    assert loop.ticks == 24 and sink.digest.estops == 1  # ticks at 0.05 .. 2.35 s, then the e-stop
    summary = sink.digest.statistics()
    assert summary["stopped_by"] == "not_following" and summary["events"]["not_following"] == 1
    assert summary["loop_health"]["2"]["not_following"] == 1


def test_continue_keeps_driving_the_others_and_the_robot_rejoins():
    outcome, sink, world, loop = run("continue", t_freeze=1.0, t_thaw=2.5)
    assert outcome.fault is None and outcome.reason == "completed" and loop.ticks == 40
    (t_nf, nf), = sink.named("not_following")
    (t_back, back), = sink.named("following")
    assert t_nf == pytest.approx(0.9 + 1.0 + CHECK_SLACK_S, abs=1e-9)
    assert 2.5 <= t_back <= 2.5 + 0.1 + 1e-9 and back["robot"] == 2
    health = sink.digest.statistics()["loop_health"]
    assert health["2"]["not_following"] == 1 and health["2"]["not_following_s"] == pytest.approx(0.6)
    assert health["1"]["not_following_s"] == health["3"]["not_following_s"] == 0.0
    # every robot was driven at every tick, the frozen one too (its agent takes commands as they come)
    assert all(v == 40 + 2 for v in loop.published.values())


def test_a_virtual_run_records_a_robot_not_following_and_changes_nothing_else():
    """``record`` (run_virtual's policy): the events and loop health of ``continue``, and the very
    commands of the same run with nobody ever judged not following (the law is not cut), where
    ``continue``'s differ once the robot stops following."""
    _, recorded, _, loop = run("stop", t_freeze=1.0, t_thaw=2.5, not_following="record")
    assert [n for _, n, _ in recorded.events if n in ("not_following", "following")] == ["not_following", "following"]
    assert loop.fault is None and loop.ticks == 40
    _, blind, _, _ = run("stop", t_freeze=1.0, t_thaw=2.5, not_following="record", max_state_age_s=100.0)
    _, cut, _, _ = run("stop", t_freeze=1.0, t_thaw=2.5, not_following="continue")
    assert not blind.named("not_following")
    assert recorded.sent == blind.sent
    assert cut.sent[:57] == blind.sent[:57] and cut.sent[57:60] != blind.sent[57:60]  # 19 ticks, to 1.9 s


def test_reports_naming_another_controller_are_not_following_at_once():
    outcome, sink, world, loop = run("stop", t_freeze=1.0, t_thaw=math.inf, other="b" * 32)
    (t_nf, nf), = sink.named("not_following")
    assert (nf["robot"], nf["reason"], nf["ctl"]) == (2, "foreign_ctl", "b" * 32)
    assert 1.0 <= t_nf <= 1.1 + 1e-9  # the first tick after the report
    assert outcome.reason == "not_following" and "controller " + "b" * 32 in outcome.fault.message


def test_edge_weights_cut_an_untrusted_robot_and_bring_it_back_edge_by_edge():
    """Edges are (1, 2), (1, 3), (2, 3). Robot 2 not following: its edges pull nobody. Following
    again, they pull robot 2 back in over REJOIN_RAMP_S; each comes back to the neighbour, over as
    long, once its margin has been REJOIN_MARGIN for REJOIN_SETTLE_S, and stops pulling it again
    if the margin falls below REJOIN_ABORT_MARGIN. The law gets every ramp's rate."""
    from fleet.run.protocol import REJOIN_ABORT_MARGIN, REJOIN_MARGIN, REJOIN_RAMP_S, REJOIN_SETTLE_S

    assert (REJOIN_RAMP_S, REJOIN_SETTLE_S) == (2.0, 1.0)  # the times below are written for these
    monitor = _monitor("continue")
    ok = np.ones(3)
    assert monitor.edge_weights(1.0, ok) is None  # everyone trusted: the law as always

    def weights(t, margins):
        w = monitor.edge_weights(t, np.array(margins, float))
        r = REJOIN_RAMP_S
        return (w.at_i.tolist(), w.at_j.tolist()), ((w.rate_i * r).tolist(), (w.rate_j * r).tolist())

    ages = np.array([0.1, 1.5, 0.1])
    monitor.following(1.0, not_following(ages, None, 1.0), ages, {})
    assert weights(1.0, ok) == (([0.0, 1.0, 0.0], [0.0, 1.0, 0.0]), ([0.0] * 3, [0.0] * 3))
    ages = np.array([0.1, 0.1, 0.1])
    monitor.following(3.0, not_following(ages, None, 1.0), ages, {})
    low, good = REJOIN_MARGIN - 0.1, REJOIN_MARGIN + 0.05
    # robot 2 (the j of (1, 2), the i of (2, 3)) pulled back in; its neighbours not yet
    assert weights(3.0, [low, 1.0, low])[0] == ([0.0, 1.0, 0.0], [0.0, 1.0, 0.0])
    assert weights(4.0, [good, 1.0, low]) == (([0.0, 1.0, 0.5], [0.5, 1.0, 0.0]), ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]))
    assert weights(4.5, [good, 1.0, low])[0] == ([0.0, 1.0, 0.75], [0.75, 1.0, 0.0])  # (1, 2) settling
    assert weights(5.0, [good, 1.0, low])[0] == ([0.0, 1.0, 1.0], [1.0, 1.0, 0.0])  # settled: it starts
    assert weights(6.0, [good, 1.0, low]) == (([0.5, 1.0, 1.0], [1.0, 1.0, 0.0]), ([1.0, 0.0, 0.0], [0.0] * 3))
    assert weights(6.125, [REJOIN_ABORT_MARGIN - 0.1, 1.0, low])[0] == ([0.0, 1.0, 1.0], [1.0, 1.0, 0.0])  # astray
    weights(6.25, [good, 1.0, good])
    assert weights(7.25, [good, 1.0, good])[0] == ([0.0, 1.0, 1.0], [1.0, 1.0, 0.0])  # both settled: they start
    assert weights(8.25, [good, 1.0, good])[0] == ([0.5, 1.0, 1.0], [1.0, 1.0, 0.5])
    assert weights(9.25, [good, 1.0, good])[0] == ([1.0] * 3, [1.0] * 3)
    assert monitor.edge_weights(9.5, ok) is None  # back in full
    # a lost agent: cut until it is back and has reported, then brought back as above
    monitor.on_gone(10.0, 3, running=True, state_age_s=0.1)
    assert weights(10.0, ok)[0] == ([1.0, 0.0, 0.0], [1.0, 0.0, 0.0])  # robot 3 is the j of (1, 3), (2, 3)
    monitor.on_alive(11.0, 3, running=True)
    assert weights(11.5, ok)[0] == ([1.0, 0.0, 0.0], [1.0, 0.0, 0.0])  # back, no state yet
    monitor.on_state(3)
    assert weights(12.0, ok)[0] == ([1.0, 0.0, 0.0], [1.0, 0.0, 0.0])  # its own pull starts now
    assert weights(12.5, ok)[0] == ([1.0, 0.0, 0.0], [1.0, 0.25, 0.25])  # (its stale margins did not count)
    assert weights(13.0, ok)[0] == ([1.0, 0.0, 0.0], [1.0, 0.5, 0.5])
    assert weights(14.0, ok)[0] == ([1.0, 0.5, 0.5], [1.0, 1.0, 1.0])


def test_a_delivery_of_a_command_not_sent_counts_for_nothing():
    """Another controller's commands reach the robot and its link events are in this run's log:
    the delivery ratio counts only this controller's sequence numbers, so it stays <= 1."""
    from fleet.log.accounting import LinkAccount

    account = LinkAccount(1)
    for seq in (1, 2, 3):
        account.on_command(seq, 0.1 * seq)
    account.on_events([{"t": 0.1 * s, "event": "delayed", "seq": s, "delay": 0.0} for s in (1, 2, 10_000, 10_001)])
    assert (account.sent, account.delivered, account.delivery_ratio) == (3, 2, pytest.approx(2 / 3))


# ------------------------------------------------------------------ the start rule: caught up


class BehindQueue(LocalQueue):
    """A controller behind its samples: each one reaches the loop ``lag_s`` after it arrived
    (the loop has no CPU for it, as while its agents start) until ``t_caught_up``; its backlog is
    the oldest sample's wait, as the real queues report it."""

    def __init__(self, clock, lag_s, t_caught_up):
        super().__init__()
        self.clock, self.lag_s, self.t_caught_up = clock, lag_s, t_caught_up

    def _visible(self):
        now = self.clock.t
        lag = self.lag_s if now < self.t_caught_up else 0.0
        return sum(1 for item in self._q if item.t + lag <= now)

    def __len__(self):
        return self._visible()

    def drain(self):
        return [self._q.popleft() for _ in range(self._visible())]

    def backlog_s(self, now):
        return max(now - self._q[0].t, 0.0) if self._q else 0.0


def start_after_backlog(lag_s, t_caught_up, startup_timeout_s=5.0):
    config = load_config(REPO / "configs" / "lab.yaml").with_overrides(network=PERFECT)
    agents = build_core(config, config.robot_ids, [0.0] * 3)
    world = SimFleet(config.fleet_id, agents)
    clock = VirtualClock(world, 0.0)
    world.samples = BehindQueue(clock, lag_s, t_caught_up)
    sink = Events(RunDigest(config.fleet_id, config.control, config.controller.law))
    settings = LoopSettings(rate_hz=10.0, n_ticks=tick_count(1.0, 10.0), startup_timeout_s=startup_timeout_s,
                            start_delay_s=START_PHASE / 10.0)
    loop = ControlLoop(ControllerCore(config.control, None, VIRTUAL_CTL), settings, world, clock, sink, EDGES)
    return loop.run(), sink


def test_the_run_starts_once_the_controller_has_caught_up_with_its_samples():
    # every robot's state is in at about 0.5 s, but the queue is 0.5 s behind until 2 s: the
    # schedule starts after that (a period's backlog at most), on states that are fresh
    outcome, sink = start_after_backlog(lag_s=0.5, t_caught_up=2.0)
    (t0, start), = sink.named("start")
    assert outcome.reason == "completed" and 2.0 <= t0 <= 2.0 + 0.1 + START_PHASE / 10.0 + 1e-9
    # the same fleet, its queue never behind: it starts as soon as every robot has a state
    outcome, sink = start_after_backlog(lag_s=0.0, t_caught_up=0.0)
    (t0, _), = sink.named("start")
    assert outcome.reason == "completed" and t0 <= 0.1 + START_PHASE / 10.0 + 1e-9


def test_a_controller_that_never_catches_up_before_the_startup_timeout_never_starts():
    outcome, sink = start_after_backlog(lag_s=0.5, t_caught_up=math.inf, startup_timeout_s=3.0)
    assert outcome.reason == "startup" and not sink.named("start")
    # behind by the oldest waiting sample's age: 0.4-0.5 s, as the samples come on the report cycle
    assert re.fullmatch(r"the controller cannot keep up with the samples of 3 robots: every robot came up, but "
                        r"its queue was 0\.[45] s behind at runtime\.startup_timeout_s = 3 s", outcome.fault.message)
    (_, fault), = sink.named("fault")
    assert fault["reason"] == "startup"


def test_states_taken_together_are_taken_as_one_by_one():
    """ControllerCore.on_states (an in-process transport's rows) leaves the controller as
    on_state of each state in turn: stale and unknown robots counted and skipped, another
    controller's robot marked foreign and one back to this controller cleared, the newest
    poses, stamps and reflected commands written."""
    config = load_config(REPO / "configs" / "lab.yaml")

    def st(seq, x, ctl=VIRTUAL_CTL, cmd_seq=3):
        return wire.State(seq, 0.1 * seq, x, -x, 0.5 * x, 0.1, 0.2, cmd_seq, False, ctl)

    batches = [([1, 2, 3], [st(0, 1.0), st(0, 2.0, "other"), st(0, 3.0)]),
               ([3, 2, 1, 9], [st(1, 3.5, cmd_seq=4), st(1, 2.5), st(0, 1.5), st(0, 9.0)]),  # 1: stale; 9: not ours
               ([2, 2], [st(2, 2.7, "other"), st(3, 2.9)])]  # one robot twice: in turn
    together, alone = (ControllerCore(config.control, None, VIRTUAL_CTL) for _ in range(2))
    for t, (rids, states) in enumerate(batches):
        taken = together.on_states(float(t), rids, states)
        assert taken == [rid for rid, state in zip(rids, states) if alone.on_state(float(t), rid, b"", state)]
    assert together.foreign().tolist() == alone.foreign().tolist() == [False, False, False]
    assert together.poses().tolist() == alone.poses().tolist()
    assert together.state_ages(5.0).tolist() == alone.state_ages(5.0).tolist() == [5.0, 3.0, 4.0]
    assert together.command_lag().tolist() == alone.command_lag().tolist()
    for rid in (1, 2, 3):
        a, b = together.links[rid], alone.links[rid]
        assert (a.state, a.states_received, a.states_stale) == (b.state, b.states_received, b.states_stale)
    assert together.links[1].states_stale == 1
    # another controller's robot, taken with others: foreign until its state names this controller
    mixed = ControllerCore(config.control, None, VIRTUAL_CTL)
    mixed.on_states(0.0, [1, 2, 3], [st(0, 1.0), st(0, 2.0, "other"), st(0, 3.0)])
    assert mixed.foreign().tolist() == [False, True, False] and mixed.foreign_ctl == {2: "other"}
    mixed.on_states(1.0, [2], [st(1, 2.0)])
    assert mixed.foreign().tolist() == [False, False, False] and mixed.foreign_ctl == {}
