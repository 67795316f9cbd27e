"""Exclusive control and loop health over real Zenoh (issue 14, items 1 and 2).

- The claim's verdict (pure), and the claim itself on real Zenoh sessions in this process
  (several controllers claiming one fleet through a router at the same instant: exactly one
  drives, trial after trial).
- ``test_second_controller_refuses_and_the_first_runs_as_without_it``: agents behind a router, a
  ``fleet-controller --no-spawn``, and a second one on the same fleet started seconds later: it
  exits 3 with one line naming the first, sends nothing, and the first's run is clean.
- ``test_simultaneous_start_exactly_one_drives``: two controllers started at the same instant,
  :data:`TRIALS` times (``FLEET_CLAIM_TRIALS``; the report's figure is 10).
- ``test_frozen_agent_stop_policy`` / ``test_frozen_agent_continue_policy``: ``kill -STOP`` of one
  agent of a 3-robot run: ``not_following`` about ``runtime.max_state_age_s`` after its last
  state; ``stop``: every robot stopped, exit 3; ``continue``: the others keep their bounds and the
  robot rejoins after ``kill -CONT``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from functools import partial
from pathlib import Path

import msgpack
import pytest
import zenoh
from conftest import REPO, _env, endpoint, free_port, unique_fleet_id, wait_until, write_config
from test_controller_e2e import PERFECT, STOP_ROUNDS, Controller, commands, event, events, link_events

from fleet.log.layout import DIAGNOSTICS_TOPIC
from fleet.log.recorder import read_messages
from fleet.net import wire
from fleet.net.samples import SampleQueue, WallClock
from fleet.net.transport import zenoh_config
from fleet.run.claim import CLAIM_WINDOW_S, ControlClaim, claim_verdict

#: Simultaneous-start trials of the process test (each about 7 s on this 2-core machine; the
#: README's figure is FLEET_CLAIM_TRIALS=10).
TRIALS = int(os.environ.get("FLEET_CLAIM_TRIALS", "1"))
A, B, C = "1" * 32, "2" * 32, "3" * 32


# --------------------------------------------------------------------------- the verdict


def test_claim_verdict():
    assert claim_verdict(B, [B], [], final=False) is None
    assert claim_verdict(B, [A, B], [], final=False) is None  # before the window: only a driver counts
    assert claim_verdict(B, [A, B, C], [], final=True) == (wire.CLAIM, A)  # the smallest id drives
    assert claim_verdict(A, [A, B, C], [], final=True) is None
    assert claim_verdict(A, [A], [C], final=False) == (wire.CONTROLLER, C)  # a driver, whatever its id
    assert claim_verdict(A, [A], [A], final=True) is None  # its own tokens


# --------------------------------------------------------------------------- Zenoh in process


class Router:
    """A Zenoh router session in this process on a free loopback port."""

    def __init__(self) -> None:
        self.port = free_port()
        self.endpoint = endpoint(self.port)
        self.session = zenoh.open(zenoh_config(listen=[self.endpoint], mode="router"))

    def client(self) -> zenoh.Session:
        return zenoh.open(zenoh_config(connect=[self.endpoint], mode="client"))

    def close(self) -> None:
        self.session.close()


@pytest.fixture
def router():
    r = Router()
    yield r
    r.close()


def _visible(session: zenoh.Session, key: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(key))


def _claim_at(go: threading.Barrier, claim: ControlClaim, results: dict, k: int) -> None:
    go.wait()
    results[k] = claim.acquire()


def test_claims_at_the_same_instant_exactly_one_drives(router):
    """Three controllers claim one fleet at once, ten times: one drives, the others name it or a
    smaller claimant; a fourth one, while the winner drives, refuses at its first look."""
    sessions = [router.client() for _ in range(4)]
    try:
        for trial in range(10):
            fleet = unique_fleet_id("cl")
            claims = [ControlClaim(s, fleet, WallClock(), window_s=0.2) for s in sessions[:3]]
            results: dict[int, str | None] = {}
            go = threading.Barrier(3)
            threads = [threading.Thread(target=_claim_at, args=(go, claims[k], results, k)) for k in range(3)]
            for th in threads:
                th.start()
            for th in threads:
                th.join(10)
            winners = [k for k, r in results.items() if r is None]
            assert len(results) == 3 and len(winners) == 1, (trial, results)
            (w,) = winners
            assert claims[w].ctl == min(c.ctl for c in claims)
            assert all(claims[w].ctl in results[k] for k in range(3) if k != w), results
            # once the winner's token has reached the router:
            assert wait_until(partial(_visible, sessions[3], wire.controller_key(fleet, claims[w].ctl)), 5.0)
            late = ControlClaim(sessions[3], fleet, WallClock(), window_s=60.0)
            t = time.monotonic()
            refusal = late.acquire()
            assert refusal is not None and f"controller {claims[w].ctl} already drives it" in refusal
            assert time.monotonic() - t < 30.0  # its 60 s window not waited: the driver seen at the first look
            for c in claims:
                c.__exit__()
    finally:
        for s in sessions:
            s.close()


# --------------------------------------------------------------------------- processes


class Agents:
    """One ``robot-agent --ids 1-3`` process, a client of the router."""

    def __init__(self, config: Path, connect: str, log: Path) -> None:
        self.log = log
        with open(log, "wb") as err:
            self.popen = subprocess.Popen(
                [sys.executable, "-m", "robot_agent.cli", "--config", str(config), "--ids", "1-3",
                 "--connect", connect], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                env=_env(), cwd=REPO)

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(5)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)


@pytest.fixture
def lab(tmp_path, router):
    """A fleet of three robots behind the router: its config, and controllers to start on it."""
    fleet = unique_fleet_id("ex")
    config = write_config(tmp_path, network=PERFECT, fleet_id=fleet, duration_s=5.0, zenoh={"mode": "client"},
                          runtime={"claim_window_s": CLAIM_WINDOW_S})  # the claim as a lab has it
    agents = Agents(config, router.endpoint, tmp_path / "agents.stderr")
    started: list[Controller] = []

    def controller(name: str, *args: str) -> Controller:
        where = tmp_path / name
        where.mkdir()
        ctl = Controller(where, config, "--no-spawn", "--connect", router.endpoint, *args)
        started.append(ctl)
        return ctl

    yield fleet, controller
    for ctl in started:
        ctl.cleanup()
    agents.stop()


def ctl_of(log) -> str:
    return event(log, "start")["ctl"]


def assert_clean_run(log, fleet: str, summary: dict, ticks: int) -> None:
    """A run as if it were alone on the fleet: every tick, every command executed by the robots
    and nothing foreign, stale or not following; the states name this controller."""
    me = ctl_of(log)
    assert summary["stopped_by"] == "completed" and summary["ticks"] == ticks and summary["missed_ticks"] == 0
    assert summary["events"]["not_following"] == 0 and summary["delivery_ratio"] == 1.0
    assert summary["violations"] == {"ppc": False, "collision": False, "connectivity": False, "angle": False}
    assert all(h["not_following_s"] == 0.0 and h["not_following"] == 0 for h in summary["loop_health"].values())
    for rid in (1, 2, 3):
        sent = {c["seq"] for _, c in commands(log, fleet, rid)}
        assert all(c.get("ctl") == me for _, c in commands(log, fleet, rid))
        counts = Counter(e["event"] for e in link_events(log, fleet, rid))
        assert counts["foreign"] == counts["stale"] == counts["duplicate"] == 0, counts
        executed = {e["seq"] for e in link_events(log, fleet, rid) if e["event"] == "executed"}
        assert executed <= sent and len(executed) >= len(sent) - STOP_ROUNDS, (len(executed), len(sent))
        states = [msgpack.unpackb(m.data) for m in log.topic(wire.state_key(fleet, rid))]
        assert {s["ctl"] for s in states} <= {me, None} and states[-1]["ctl"] == me  # None: before the first


@pytest.mark.process
def test_second_controller_refuses_and_the_first_runs_as_without_it(lab):
    fleet, controller = lab
    first = controller("first")
    first.wait_running()
    time.sleep(1.0)  # the first drives: about 3 s after it started
    t = time.monotonic()
    second = controller("second")
    assert second.wait(20) == 3, second.stderr()
    took = time.monotonic() - t
    assert first.popen.poll() is None  # it refused while the first was driving
    assert first.wait(30) == 0, first.stderr()
    log = read_messages(first.log)
    me = ctl_of(log)
    lines = second.stderr().strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in second.stderr(), lines
    assert lines[0].startswith("fleet-controller: error: ") and f"controller {me} already drives it" in lines[0]
    assert wire.controller_key(fleet, me) in lines[0]
    assert second.stdout() == ""
    refused = read_messages(second.log)  # its log: the refusal, no run, no command
    assert event(refused, "fault")["reason"] == "controller"
    assert not [e for e in events(refused) if e["event"] == "start"]
    assert not any(commands(refused, fleet, rid) for rid in (1, 2, 3))
    assert_clean_run(log, fleet, first.summary(), ticks=50)
    print(f"second controller exited 3 after {took:.2f} s (process start to exit)")


@pytest.mark.process
def test_simultaneous_start_exactly_one_drives(lab):
    fleet, controller = lab
    drivers = []
    for trial in range(TRIALS):
        pair = [controller(f"t{trial}{k}", "--duration", "1.0") for k in range(2)]  # at the same instant
        codes = sorted(c.wait(40) for c in pair)
        assert codes == [0, 3], [(c.popen.returncode, c.stderr()) for c in pair]
        winner, loser = sorted(pair, key=lambda c: c.popen.returncode)
        log = read_messages(winner.log)
        me = ctl_of(log)
        (line,) = loser.stderr().strip().splitlines()
        assert f"controller {me} " in line, line
        refused = read_messages(loser.log)
        assert not any(commands(refused, fleet, rid) for rid in (1, 2, 3))
        assert_clean_run(log, fleet, winner.summary(), ticks=10)
        drivers.append("claim" if "at the same time" in line else "driver")
    print(f"{TRIALS}/{TRIALS} simultaneous trials: one driver; the loser saw: {Counter(drivers)}")


class Watch:
    """A peer session on the controller's endpoint that stamps the fleet's e-stop when it comes."""

    def __init__(self, port: int, fleet: str) -> None:
        self.session = zenoh.open(zenoh_config(connect=[endpoint(port)]))
        self.estops = SampleQueue()
        self.sub = self.session.declare_subscriber(wire.estop_key(fleet), self.estops.callback("estop"))

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _frozen_run(tmp_path, policy: str, duration: float, **runtime):
    fleet = unique_fleet_id("fz")
    port = free_port()
    config = write_config(tmp_path, network=PERFECT, fleet_id=fleet, duration_s=duration,
                          runtime={"on_agent_loss": policy, **runtime})
    ctl = Controller(tmp_path, config, "--listen", endpoint(port))
    return fleet, port, ctl


def _resume(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGCONT)
    except ProcessLookupError:
        pass


@pytest.mark.process
def test_frozen_agent_stop_policy(tmp_path):
    """``on_breach: continue``, to see the agent-loss policy alone: in the lab's first seconds a
    neighbour pulled towards the frozen robot's stale pose can break its heading bound before the
    state is old enough (0.5 s after the freeze, once in a trial), and under ``on_breach: stop``
    the run then ends as ``breach`` (every robot stopped, exit 0)."""
    fleet, port, ctl = _frozen_run(tmp_path, "stop", 60.0, on_breach="continue")
    watch = None
    try:
        ctl.wait_running()
        watch = Watch(port, fleet)
        time.sleep(1.0)
        os.kill(ctl.agent_pids[2], signal.SIGSTOP)
        t_stop = time.time()
        estop = watch.estops.get(10.0)  # the controller's e-stop: then let the agent see it
        _resume(ctl.agent_pids[2])
        assert estop is not None, ctl.stderr()
        assert ctl.wait(20) == 3, ctl.stderr()
    finally:
        _resume(ctl.agent_pids.get(2, -1))
        if watch is not None:
            watch.close()
        ctl.cleanup()
    last = ctl.stderr().strip().splitlines()[-1]
    assert last.startswith("fleet-controller: error: robot 2 not following: newest state"), last
    log = read_messages(ctl.log)
    nf = event(log, "not_following")
    assert (nf["robot"], nf["reason"], nf["policy"]) == (2, "state_age", "stop")
    rx = [m.log_time_s for m in log.topic(wire.state_key(fleet, 2)) if m.log_time_s < nf["t"]]
    assert nf["t"] - rx[-1] >= 1.0  # not before its newest state was max_state_age_s old ...
    noticed = nf["t"] - t_stop
    assert noticed < 1.0 + 0.25, noticed  # ... and about then (1 s, plus a loaded machine's wake-up)
    assert event(log, "stop")["reason"] == "not_following" and len(log.topic(wire.estop_key(fleet))) == 1
    summary = ctl.summary() if ctl.stdout() else None
    assert summary is None or summary["stopped_by"] == "not_following"
    for rid in (1, 2, 3):  # every robot stopped: zero commands, then its last state says stopped
        after = [c for t, c in commands(log, fleet, rid) if t >= nf["t"]]
        assert len(after) == STOP_ROUNDS and all(c["v"] == 0.0 and c["w"] == 0.0 for c in after)
        final = msgpack.unpackb(log.topic(wire.state_key(fleet, rid))[-1].data)
        assert final["stopped"] and final["v"] == 0.0, (rid, final)
    print(f"frozen agent noticed {noticed:.3f} s after kill -STOP, "
          f"{nf['t'] - rx[-1]:.3f} s after its last state")


@pytest.mark.process
def test_frozen_agent_continue_policy(tmp_path):
    """``max_state_age_s: 0.5``: the neighbours are pulled towards the frozen robot's stale pose
    until it is noticed, and in the first seconds of the lab run (the law's transient) a whole
    second of that can break a neighbour's bound (3 of 6 trials with the default 1 s).

    ``on_breach: continue``, as in the stop-policy test, to see the agent-loss policy alone: what
    is checked is the others' bounds at every tick. The thawed robot's own edges are not: it comes
    back where its firmware took it during the freeze, and once in a while (1 full suite in 5 on
    the 2-core machine) its edge then breaks a bound, which under the default ``on_breach: stop``
    ends the run as ``breach`` (the governing rule, tested in tests/test_breach_policy.py)."""
    fleet, port, ctl = _frozen_run(tmp_path, "continue", 7.0, max_state_age_s=0.5, on_breach="continue")
    try:
        ctl.wait_running()
        time.sleep(1.5)
        os.kill(ctl.agent_pids[2], signal.SIGSTOP)
        t_stop = time.time()
        time.sleep(2.5)
        os.kill(ctl.agent_pids[2], signal.SIGCONT)
        t_cont = time.time()
        assert ctl.wait(30) == 0, ctl.stderr()
    finally:
        _resume(ctl.agent_pids.get(2, -1))
        ctl.cleanup()
    log = read_messages(ctl.log)
    nf, back = event(log, "not_following"), event(log, "following")
    assert (nf["robot"], nf["policy"], back["robot"]) == (2, "continue", 2)
    assert t_stop < nf["t"] < t_stop + 0.75 and t_cont < back["t"] < t_cont + 1.0
    assert event(log, "stop")["reason"] == "completed"
    diags = [m.decode() for m in log.topic(DIAGNOSTICS_TOPIC)]
    assert len(diags) == 70
    during = [d for d in diags if nf["t"] < d["t"] < back["t"]]
    assert during and all(d["not_following"] == [2] and d["stale_edges"] == [True, False, True] for d in during)
    # the others keep their bounds: edge 1-3 and the headings of 1 and 3, at every tick
    assert all(d["edge_margin"][1] > 0 and not d["angle_breach"][0] and not d["angle_breach"][2] for d in diags)
    after = [d for d in diags if d["t"] > back["t"] + 0.3]
    assert after and all(d["not_following"] == [] and d["state_ages"][1] < 0.3 for d in after)
    for rid in (1, 3):  # driven at every tick
        cmds = [c for _, c in commands(log, fleet, rid)]
        assert len(cmds) == 70 + STOP_ROUNDS and all(c["v"] != 0.0 or c["w"] != 0.0 for c in cmds[:-STOP_ROUNDS])
    # robot 2 follows again: it executes this controller's commands after the thaw
    executed = [e for e in link_events(log, fleet, 2) if e["event"] == "executed" and e["t"] > t_cont]
    assert len(executed) >= 10
    summary = ctl.summary()
    assert summary["events"]["not_following"] == 1
    assert 1.0 <= summary["loop_health"]["2"]["not_following_s"] <= 2.5
    worst = min(min(d["edge_margin"][1], d["angle_margin"][0], d["angle_margin"][2]) for d in diags)
    print(f"frozen 2.5 s under continue: noticed {nf['t'] - t_stop:.3f} s after kill -STOP, following "
          f"{back['t'] - t_cont:.3f} s after kill -CONT; the others' worst margin {worst:+.3f}")


@pytest.mark.process
def test_a_rogue_senders_commands_are_foreign_and_never_executed(lab, router):
    """Commands stamped with another controller's id, published straight onto robot 1's cmd key
    while the controller drives (a sender that ignores the tokens): every one a ``foreign`` link
    event naming it, none executed, and the run's delivery ratio still counts only its own."""
    fleet, controller = lab
    states = SampleQueue()
    sub = router.session.declare_subscriber(wire.state_key(fleet, 1), states.callback("state"))
    first = controller("first", "--duration", "3.0")
    first.wait_running()
    obeys: list[str | None] = []  # until robot 1 obeys the controller (first come, first obeyed)
    while not any(obeys) and first.popen.poll() is None:
        item = states.get(1.0)
        obeys += [] if item is None else [wire.decode_state(item.payload).ctl]
    sub.undeclare()
    rogue = "f" * 32
    pub = router.session.declare_publisher(wire.cmd_key(fleet, 1), congestion_control=zenoh.CongestionControl.BLOCK)
    for k in range(20):
        pub.put(wire.encode_command(wire.Command(10_000 + k, time.time(), -0.5, 0.5, rogue)))
        time.sleep(0.02)
    pub.undeclare()
    assert first.wait(30) == 0, first.stderr()
    log = read_messages(first.log)
    assert obeys[-1] == ctl_of(log)
    events1 = link_events(log, fleet, 1)
    assert [(e["seq"], e["ctl"]) for e in events1 if e["event"] == "foreign"] == [(10_000 + k, rogue) for k in range(20)]
    sent = {c["seq"] for _, c in commands(log, fleet, 1)}
    assert {e["seq"] for e in events1 if e["event"] == "executed"} <= sent
    summary = first.summary()
    assert summary["link"]["1"]["link_events"]["foreign"] == 20 and summary["delivery_ratio"] == 1.0
    assert summary["events"]["not_following"] == 0
