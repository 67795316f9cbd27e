"""Reliability: bad wire input, faults, nothing lost, isolation of fleets (issue 7).

Real processes and real Zenoh on loopback. Where several sessions must reach each other, the
test process runs a Zenoh *router* session (``Router``) that every process connects to as a
client (``zenoh: {mode: client}``; a router does not forward between peers, which are expected
to mesh), and the test publishes its fuzz from that router.

- ``test_agent_rejects_cmd_fuzz_and_never_moves``: 4,500 generated payloads on one agent's
  ``cmd`` key (4,000 invalid, 500 valid but with a rewound sequence number): each one counted
  as ``rejected`` or ``stale`` in the agent's link events, the true pose never changes.
- ``test_any_estop_payload_latches``: an empty payload on ``estop`` stops the agent, 300 more
  fuzzed ones change nothing, and later valid commands are refused (``estopped``).
- ``test_controller_and_agents_under_a_flood``: a 6 s ``fleet-controller`` run whose three
  agents' ``cmd`` keys and ``state`` keys are flooded with 6,000 invalid payloads, 300 rewound
  states and 100 states of a robot not in the fleet: no process dies, every reject is counted
  (controller: ``states_rejected`` in the summary and ``state_rejected`` events; agents:
  ``rejected`` link events), no robot executes anything its controller did not send, and the
  commands published equal the commands logged.
- ``test_interrupted_runs_lose_no_command``: SIGINT and SIGTERM: published == logged, per robot.
- ``test_controller_sigkill_agents_stop_within_watchdog``: agents started elsewhere (no parent
  watch): after a kill -9 of the controller each robot's true velocity is 0 by the firmware
  watchdog plus its braking time, and the log loses at most the last second.
- ``test_two_fleets_share_a_router_and_never_interact``: two fleets with the same robot ids on
  one router: the router carries both, neither log nor agent sees the other's messages.

Agent killed mid-run (noticed < 0.5 s, policy ``stop``), and the ``continue`` policy with a
restarted agent rejoining, are in tests/test_controller_e2e.py; an unwritable log directory
failing before anything moves is there too.
"""

from __future__ import annotations

import math
import signal
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import endpoint, free_port, unique_fleet_id, wait_until, write_config
from test_controller_e2e import PERFECT, Controller, commands, link_events

from emulator.firmware import FirmwareParams
from fleet.errors import WireError
from fleet.log.recorder import read_messages
from fleet.net import wire
from fleet.net.samples import SampleQueue
from fleet.net.transport import zenoh_config
from fleet.run.loop import MAX_REJECT_EVENTS
from fleet.run.realtime import FLUSH_PERIOD_S

UP_S = 20.0
BLOCK = zenoh.CongestionControl.BLOCK

# --------------------------------------------------------------------------- fuzz payloads

_CMD_FIELDS = {"seq": "int", "stamp": "float", "v": "float", "w": "float"}
_STATE_FIELDS = {"seq": "int", "stamp": "float", "x": "float", "y": "float", "theta": "float", "v": "float",
                 "w": "float", "cmd_seq": "int", "stopped": "bool"}
_WRONG = [None, "1.0", b"\x01", [1.0], {"v": 1.0}, msgpack.ExtType(7, b"x")]
_JUNK_OBJECTS = [None, True, 0, -1, 1.5, "cmd", b"cmd", [], [1, 2, 3], {}, {"a": 1}, [{"seq": 1}],
                 msgpack.ExtType(1, b"\x00" * 8), "x" * 1000, list(range(100))]


def _valid(fields: dict[str, str], rng: np.random.Generator) -> dict:
    out = {}
    for name, kind in fields.items():
        if kind == "int":
            out[name] = int(rng.integers(0, 1000))
        elif kind == "bool":
            out[name] = bool(rng.integers(0, 2))
        else:
            out[name] = float(rng.normal())
    return out


def _mutant(fields: dict[str, str], rng: np.random.Generator) -> bytes:
    """One payload that is not a valid message of ``fields`` (see ``fuzz_payloads``)."""
    base = _valid(fields, rng)
    name = str(rng.choice(list(fields)))
    kind = fields[name]
    how = int(rng.integers(0, 11))
    if how == 0:  # random bytes
        return rng.bytes(int(rng.integers(0, 96)))
    if how == 1:  # msgpack, but not a map
        return msgpack.packb(_JUNK_OBJECTS[int(rng.integers(0, len(_JUNK_OBJECTS)))])
    if how == 2:  # a field missing
        del base[name]
    elif how == 3:  # a field of the wrong type
        wrong = list(_WRONG) + ([1.5, True] if kind == "int" else [True] if kind == "float" else [1, 0.0])
        base[name] = wrong[int(rng.integers(0, len(wrong)))]
    elif how == 4:  # not finite (or, for ints/bools, a float)
        base[name] = [math.nan, math.inf, -math.inf][int(rng.integers(0, 3))]
    elif how == 5:  # huge numbers
        if kind == "int":
            base[name] = int(rng.integers(2**63, 2**64 - 1, dtype=np.uint64))
        elif kind == "float" and name in ("v", "w"):
            base[name] = float(10.0 ** rng.uniform(6.1, 308))
        else:
            base[name] = "9" * 400
    elif how == 6:  # negative sequence numbers (below -1 for cmd_seq)
        base[name if kind == "int" else "seq"] = -int(rng.integers(2, 2**62))
    elif how == 7:  # extra fields do not excuse a bad one
        base.update({f"extra{k}": k for k in range(int(rng.integers(1, 20)))})
        base[name] = None
    elif how == 8:  # byte-string keys
        return msgpack.packb({k.encode(): v for k, v in base.items()}, use_bin_type=True)
    elif how == 9:  # a valid message cut short
        full = msgpack.packb(base)
        return full[: int(rng.integers(0, len(full)))]
    else:  # deep nesting in a field
        nested: object = 1.0
        for _ in range(int(rng.integers(10, 200))):
            nested = [nested]
        base[name] = nested
    return msgpack.packb(base)


def fuzz_payloads(kind: str, n: int, seed: int) -> list[bytes]:
    """``n`` distinct-ish payloads that ``wire.decode_command`` (``kind="cmd"``) or
    ``wire.decode_state`` (``"state"``) must reject: random bytes, msgpack that is not a map,
    missing fields, wrong types, NaN/inf, huge numbers, negative sequence numbers, extra fields
    with a bad one, byte keys, truncated messages, deep nesting. Checked here to be invalid."""
    rng = np.random.default_rng(seed)
    fields = _CMD_FIELDS if kind == "cmd" else _STATE_FIELDS
    decode = wire.decode_command if kind == "cmd" else wire.decode_state
    out: list[bytes] = []
    while len(out) < n:
        payload = _mutant(fields, rng)
        try:
            decode(payload)
        except WireError:
            out.append(payload)
    return out


def test_fuzz_payloads_are_all_invalid_and_varied():
    for kind in ("cmd", "state"):
        payloads = fuzz_payloads(kind, 2000, 1)
        assert len(set(payloads)) > 1500
        reasons = Counter()
        decode = wire.decode_command if kind == "cmd" else wire.decode_state
        for p in payloads:
            try:
                decode(p)
            except WireError as exc:
                reasons[str(exc).split(":")[1].strip().split(" ")[0]] += 1
        assert len(reasons) >= 5, reasons


def _publish_paced(pubs_and_payloads: list[tuple[zenoh.Publisher, bytes]], burst: int = 100,
                   pause_s: float = 0.01) -> None:
    """Put every payload, ``burst`` at a time, so no receiver's bounded queue overflows."""
    for k, (pub, payload) in enumerate(pubs_and_payloads):
        pub.put(payload)
        if k % burst == burst - 1:
            time.sleep(pause_s)


# --------------------------------------------------------------------------- a router to meet at


class Router:
    """A Zenoh router session in the test process on a free loopback port, with inboxes."""

    def __init__(self) -> None:
        self.port = free_port()
        self.session = zenoh.open(zenoh_config(listen=[endpoint(self.port)], mode="router"))
        self._entities: list = []

    @property
    def endpoint(self) -> str:
        return endpoint(self.port)

    def inbox(self, key: str, maxsize: int = 200_000) -> SampleQueue:
        q = SampleQueue(maxsize=maxsize)
        self._entities.append(self.session.declare_subscriber(key, q.callback(key)))
        return q

    def alive(self, key: str) -> SampleQueue:
        q = SampleQueue()
        self._entities.append(self.session.liveliness().declare_subscriber(key, q.callback("alive"), history=True))
        return q

    def publisher(self, key: str) -> zenoh.Publisher:
        pub = self.session.declare_publisher(key, congestion_control=BLOCK)
        self._entities.append(pub)
        return pub

    def close(self) -> None:
        for e in self._entities:
            try:
                e.undeclare()
            except zenoh.ZError:
                pass
        self.session.close()


@pytest.fixture
def router() -> Iterator[Router]:
    r = Router()
    yield r
    r.close()


def _wait_tokens(queue: SampleQueue, n: int, timeout: float = UP_S) -> set[str]:
    keys: set[str] = set()
    deadline = time.monotonic() + timeout
    while len(keys) < n and time.monotonic() < deadline:
        item = queue.get(0.1)
        if item is not None:
            keys.add(item.key)
    assert len(keys) >= n, f"only {sorted(keys)} came up"
    return keys


def _decoded(queue: SampleQueue) -> list[tuple[float, dict]]:
    return [(item.t, msgpack.unpackb(item.payload)) for item in queue.drain()]


# --------------------------------------------------------------------------- one agent, fuzzed

N_AGENT_BAD = 4000
N_AGENT_REWOUND = 500
N_ESTOP_FUZZ = 300
ROBOT = 2


@pytest.fixture
def lone_agent(tmp_path, spawn_agent, router):
    """Robot 2's agent connected to the router, up, with state/truth/link inboxes."""
    fleet = unique_fleet_id("fz")
    config = write_config(tmp_path, network=PERFECT, fleet_id=fleet)
    base = f"fleet/{fleet}/robot/{ROBOT}"
    inbox = {leaf: router.inbox(f"{base}/{leaf}") for leaf in ("state", "truth", "link")}
    alive = router.alive(f"{base}/alive")
    agent = spawn_agent(config, ROBOT, connect=[router.endpoint])
    _wait_tokens(alive, 1)
    assert wait_until(lambda: len(inbox["truth"]) >= 2, 5.0), agent.stderr()
    return fleet, agent, inbox


def _events(inbox) -> list[dict]:
    return [ev for _, batch in _decoded(inbox["link"]) for ev in batch["events"]]


@pytest.mark.process
def test_agent_rejects_cmd_fuzz_and_never_moves(router, lone_agent):
    fleet, agent, inbox = lone_agent
    pose0 = _decoded(inbox["truth"])[-1][1]
    _events(inbox)
    pub = router.publisher(wire.cmd_key(fleet, ROBOT))
    # one valid zero-velocity command with a high seq: executed, nothing moves ...
    pub.put(wire.encode_command(wire.Command(10_000, time.time(), 0.0, 0.0)))
    time.sleep(0.2)
    # ... then invalid payloads and valid-looking commands with rewound seqs, interleaved
    bad = fuzz_payloads("cmd", N_AGENT_BAD, seed=11)
    rng = np.random.default_rng(12)
    rewound = [wire.encode_command(wire.Command(int(s), time.time(), 0.5, 0.5))
               for s in rng.integers(0, 10_000, N_AGENT_REWOUND)]
    mixed = bad + rewound
    order = rng.permutation(len(mixed))
    _publish_paced([(pub, mixed[k]) for k in order])
    assert wait_until(lambda: agent.alive() and len(inbox["link"]) > 0, 2.0)
    time.sleep(0.5)  # the link batch of the last report cycle

    assert agent.alive(), agent.stderr()
    events = _events(inbox)
    counts = Counter(ev["event"] for ev in events)
    assert counts["rejected"] == N_AGENT_BAD, counts
    assert counts["stale"] == N_AGENT_REWOUND, counts
    assert counts["executed"] == 1 and counts["duplicate"] == 0, counts
    assert all(ev.get("reason") for ev in events if ev["event"] == "rejected")
    assert {ev["seq"] for ev in events if ev["event"] == "executed"} == {10_000}
    # no sample of the true pose moved, no velocity was ever executed
    truth = [m for _, m in _decoded(inbox["truth"])]
    assert len(truth) >= 10
    for m in truth:
        assert (m["x"], m["y"], m["theta"]) == (pose0["x"], pose0["y"], pose0["theta"])
        assert m["v"] == 0.0 and m["w"] == 0.0
    states = [m for _, m in _decoded(inbox["state"])]
    assert states and all(s["cmd_seq"] in (-1, 10_000) for s in states)
    assert "Traceback" not in agent.stderr()


@pytest.mark.process
def test_any_estop_payload_latches(router, lone_agent):
    fleet, agent, inbox = lone_agent
    pose0 = _decoded(inbox["truth"])[-1][1]
    cmd = router.publisher(wire.cmd_key(fleet, ROBOT))
    estop = router.publisher(wire.estop_key(fleet))
    estop.put(b"")  # the emptiest payload stops the robot
    assert wait_until(lambda: any(s["stopped"] for _, s in _decoded(inbox["state"])), 1.0)
    rng = np.random.default_rng(5)
    fuzz = fuzz_payloads("cmd", N_ESTOP_FUZZ // 2, seed=6)
    fuzz += [rng.bytes(int(n)) for n in rng.integers(0, 200, N_ESTOP_FUZZ // 2)]
    _publish_paced([(estop, p) for p in fuzz])
    for k in range(5):  # valid commands after the e-stop: refused
        cmd.put(wire.encode_command(wire.Command(1 + k, time.time(), 0.5, 0.5)))
        time.sleep(0.05)
    time.sleep(0.5)
    assert agent.alive(), agent.stderr()
    events = _events(inbox)
    counts = Counter(ev["event"] for ev in events)
    assert counts["estop"] == 1 and counts["estopped"] == 5 and counts["executed"] == 0, counts
    states = [s for _, s in _decoded(inbox["state"])]
    assert states and all(s["stopped"] and s["v"] == 0.0 for s in states)
    for _, m in _decoded(inbox["truth"]):
        assert (m["x"], m["y"], m["theta"], m["v"]) == (pose0["x"], pose0["y"], pose0["theta"], 0.0)


# --------------------------------------------------------------------------- controller and agents, flooded

N_FLOOD_STATE = 3000
N_FLOOD_CMD = 3000
N_REWOUND_STATE = 300
N_FOREIGN = 100


def _start_fleet(tmp_path: Path, spawn_agent, started: list, router: Router, fleet: str, duration: float,
                 name: str = "test.yaml", robots: list | None = None, formation: dict | None = None,
                 subdir: str | None = None):
    """Agents connected to the router, and a --no-spawn controller connected to it, running."""
    where = tmp_path / subdir if subdir else tmp_path
    where.mkdir(exist_ok=True)
    extra = {}
    if robots is not None:
        extra = {"robots": robots, "formation": formation}
    # clients of the router: a router does not forward between peers (they are expected to
    # mesh, which needs scouting); clients are what a lab with a zenohd router would use
    config = write_config(where, name, network=PERFECT, fleet_id=fleet, duration_s=duration,
                          zenoh={"mode": "client"}, **extra)
    ids = [r["id"] for r in robots] if robots else [1, 2, 3]
    agents = {rid: spawn_agent(config, rid, connect=[router.endpoint]) for rid in ids}
    ctl = Controller(where, config, "--no-spawn", "--connect", router.endpoint)
    started.append(ctl)
    return config, agents, ctl


@pytest.fixture
def controllers() -> Iterator[list[Controller]]:
    started: list[Controller] = []
    yield started
    for ctl in started:
        ctl.cleanup()


@pytest.mark.process
def test_controller_and_agents_under_a_flood(tmp_path, spawn_agent, controllers, router):
    fleet = unique_fleet_id("fl")
    _, agents, ctl = _start_fleet(tmp_path, spawn_agent, controllers, router, fleet, duration=6.0)
    ctl.wait_running()
    states = router.inbox(wire.state_key(fleet, "*"))
    time.sleep(0.3)
    ids = (1, 2, 3)
    state_pubs = {rid: router.publisher(wire.state_key(fleet, rid)) for rid in ids}
    cmd_pubs = {rid: router.publisher(wire.cmd_key(fleet, rid)) for rid in ids}
    foreign = router.publisher(wire.state_key(fleet, 99))
    bad_states = fuzz_payloads("state", N_FLOOD_STATE, seed=21)
    bad_cmds = fuzz_payloads("cmd", N_FLOOD_CMD, seed=22)
    # valid states with seq 0 and a pose far away: older than what the controller has, so stale
    rewound = [wire.encode_state(wire.State(0, time.time(), 50.0, 50.0, 0.0, 0.0, 0.0, -1, False))
               for _ in range(N_REWOUND_STATE)]
    good = wire.encode_state(wire.State(1, time.time(), 0.0, 0.0, 0.0, 0.0, 0.0, -1, False))
    plan = ([(state_pubs[ids[k % 3]], p) for k, p in enumerate(bad_states)]
            + [(cmd_pubs[ids[k % 3]], p) for k, p in enumerate(bad_cmds)]
            + [(state_pubs[ids[k % 3]], p) for k, p in enumerate(rewound)]
            + [(foreign, good)] * N_FOREIGN)
    order = np.random.default_rng(23).permutation(len(plan))
    t_flood = time.time()
    _publish_paced([plan[k] for k in order], burst=200)
    flood_s = time.time() - t_flood
    assert flood_s < 3.5, f"the flood took {flood_s:.1f} s, too long for the 6 s run"
    print(f"flood: {len(plan)} payloads in {flood_s:.2f} s")

    assert ctl.wait(30) == 0, ctl.stderr()
    assert "Traceback" not in ctl.stderr()
    assert all(a.alive() for a in agents.values()), [a.stderr() for a in agents.values()]
    summary = ctl.summary()
    log = read_messages(ctl.log)
    assert not log.truncated and summary["stopped_by"] == "completed"
    # the controller counted every reject, per robot, and logged the first ones with reasons
    assert summary["states_rejected"] == N_FLOOD_STATE
    assert summary["unrecorded_samples"] == N_FOREIGN
    assert summary["queue_dropped"] == 0
    for rid in ids:
        link = summary["link"][str(rid)]
        assert link["states_rejected"] == N_FLOOD_STATE // 3, link
        assert link["states_stale"] == N_REWOUND_STATE // 3, link
    rejected_events = [e for e in (m.decode() for m in log.topic("/controller/events")) if e["event"] == "state_rejected"]
    assert len(rejected_events) == min(N_FLOOD_STATE, MAX_REJECT_EVENTS)
    assert all(e["robot"] in ids and e["reason"].startswith("state") for e in rejected_events)
    # the controller never believed a forged pose: its diagnostics stay near the real formation
    diags = [m.decode() for m in log.topic("/controller/diagnostics")]
    assert all(all(abs(e) < 1.0 for e in d["distance_errors"]) for d in diags)
    # nothing lost: what it published is what it logged
    assert summary["commands_published"] == summary["commands_logged"] > 0
    for rid in ids:
        sent = commands(log, fleet, rid)
        assert summary["link"][str(rid)]["commands_published"] == len(sent)
        seqs = {c["seq"] for _, c in sent}
        events = link_events(log, fleet, rid)
        counts = Counter(ev["event"] for ev in events)
        # every fuzzed command was rejected by the agent, and counted
        assert counts["rejected"] == N_FLOOD_CMD // 3, counts
        # the agent executed nothing its controller did not send
        for name in ("delayed", "delivered", "executed"):
            assert {ev["seq"] for ev in events if ev["event"] == name} <= seqs, name
        assert counts["stale"] == counts["duplicate"] == 0, counts
    # the agents' own reports (the router also hears the fuzz, all invalid, and the forged
    # rewound states at x = 50 m) only ever name commands of the controller
    sent_seqs = {rid: {c["seq"] for _, c in commands(log, fleet, rid)} | {-1} for rid in ids}
    own = 0
    for item in states.drain():
        rid = int(item.key.split("/")[3])
        try:
            s = wire.decode_state(item.payload)
        except WireError:
            continue
        if rid in ids and s.x != 50.0:
            own += 1
            assert s.cmd_seq in sent_seqs[rid], (rid, s)
    assert own >= 3 * 40


# --------------------------------------------------------------------------- nothing lost


@pytest.mark.process
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_runs_lose_no_command(tmp_path, sig):
    fleet = unique_fleet_id("sg")
    config = write_config(tmp_path, network=PERFECT, fleet_id=fleet, duration_s=60.0)
    ctl = Controller(tmp_path, config)
    try:
        ctl.wait_running()
        time.sleep(1.2)
        ctl.popen.send_signal(sig)
        assert ctl.wait(15) == 0, ctl.stderr()
        summary = ctl.summary()
        assert summary["stopped_by"] == sig.name
        log = read_messages(ctl.log)
        assert not log.truncated
        logged = {rid: len(commands(log, fleet, rid)) for rid in (1, 2, 3)}
        assert all(n >= 10 for n in logged.values()), logged
        assert summary["commands_published"] == summary["commands_logged"] == sum(logged.values())
        for rid, n in logged.items():
            assert summary["link"][str(rid)]["commands_published"] == n
    finally:
        ctl.cleanup()


@pytest.mark.process
def test_controller_sigkill_agents_stop_within_watchdog(tmp_path, spawn_agent, controllers, router):
    """Agents elsewhere (not children: only their watchdog can stop them) keep reporting over the
    router after the controller is killed: every robot's true velocity reaches 0 within the
    watchdog plus the time to brake from the velocity it had; the log lost at most 1 s."""
    fleet = unique_fleet_id("k9")
    _, agents, ctl = _start_fleet(tmp_path, spawn_agent, controllers, router, fleet, duration=60.0)
    truth = router.inbox(wire.truth_key(fleet, "*"))
    ctl.wait_running()
    time.sleep(2.5)
    t_kill = time.time()
    ctl.popen.kill()
    ctl.popen.wait(5)
    time.sleep(FirmwareParams().watchdog_s + 1.5)
    fw = FirmwareParams()
    per_robot: dict[int, list[dict]] = {}
    for item in truth.drain():
        per_robot.setdefault(int(item.key.split("/")[3]), []).append(msgpack.unpackb(item.payload))
    assert set(per_robot) == {1, 2, 3}
    worst = 0.0
    for rid, samples in per_robot.items():
        before = [s for s in samples if s["stamp"] <= t_kill]
        after = [s for s in samples if s["stamp"] > t_kill]
        assert before and after
        moving = before[-1]
        assert abs(moving["v"]) > 0.0 or abs(moving["w"]) > 0.0, "robots should be moving at the kill"
        # braking starts from the speed the last command had ramped it to when the watchdog fired
        # (at most the fastest it went between the kill and then)
        until_trip = [s for s in samples if t_kill - 0.2 <= s["stamp"] <= t_kill + fw.watchdog_s + 0.05]
        braking = max(max(abs(s["v"]) / fw.decel_v, abs(s["w"]) / fw.decel_w) for s in until_trip)
        # the firmware's pose and velocities are those at a report's stamp, whenever the agent's
        # timer got to it: the stop is judged on the stamps (a report the timer sent late on a
        # loaded machine shows the rest late, not the robot moving longer); 0.05 s for the last
        # command's way through the router
        stopped_by = t_kill + fw.watchdog_s + braking + 0.05
        at_rest = [s["stamp"] for s in after if s["v"] == 0.0 and s["w"] == 0.0]
        assert at_rest, f"robot {rid} never stopped"
        t_rest = at_rest[0]
        assert all(s["v"] == 0.0 and s["w"] == 0.0 for s in after if s["stamp"] >= t_rest)
        last_moving = max(s["stamp"] for s in samples if s["stamp"] < t_rest)
        assert last_moving <= stopped_by, (rid, last_moving - t_kill, stopped_by - t_kill)
        # and the reports went on while it braked: the rest was reported in the next report or so
        assert t_rest - last_moving <= fw.report_period_s + 0.25, (rid, t_rest - last_moving)
        # nothing stopped it early: it kept executing the last command until the watchdog
        assert all(abs(s["v"]) > 0 or abs(s["w"]) > 0 for s in after if s["stamp"] < t_kill + fw.watchdog_s - 0.2)
        worst = max(worst, t_rest - t_kill)
    assert worst <= 2.5 + 0.6  # the ~2.5 s of the issue, plus braking from up to 0.45 m/s
    assert all(a.alive() for a in agents.values())
    log = read_messages(ctl.log)
    assert log.truncated
    last_cmd = max(m.log_time_s for rid in (1, 2, 3) for m in log.topic(wire.cmd_key(fleet, rid)))
    assert t_kill - last_cmd <= FLUSH_PERIOD_S + 0.05, t_kill - last_cmd
    print(f"kill -9: robots at rest {worst:.2f} s after, log lost the last {t_kill - last_cmd:.2f} s")


# --------------------------------------------------------------------------- isolation

_PAIR = [{"id": 1, "pose": [0.95, 0.6, 0.0]}, {"id": 2, "pose": [0.0, 0.0, 0.0]}]
_PAIR_FORMATION = {"edges": [[1, 2]], "distances": [1.0]}


@pytest.mark.process
def test_two_fleets_share_a_router_and_never_interact(tmp_path, spawn_agent, controllers, router):
    fleets = (unique_fleet_id("fa"), unique_fleet_id("fb"))
    spy = router.inbox("fleet/**")
    runs = {}
    for k, fleet in enumerate(fleets):
        runs[fleet] = _start_fleet(tmp_path, spawn_agent, controllers, router, fleet, duration=3.0,
                                   robots=_PAIR, formation=_PAIR_FORMATION, subdir=f"fleet{k}")
    for _, _, ctl in runs.values():
        ctl.wait_running()
    for _, _, ctl in runs.values():
        assert ctl.wait(30) == 0, ctl.stderr()
    seen = Counter(item.key.split("/")[1] + "/" + item.key.split("/")[-1] for item in spy.drain())
    for fleet in fleets:  # one network: the router carried both fleets' commands and states
        assert seen[f"{fleet}/cmd"] >= 50 and seen[f"{fleet}/state"] >= 50, seen
    for fleet, (_, agents, ctl) in runs.items():
        other = fleets[1 - fleets.index(fleet)]
        summary = ctl.summary()
        log = read_messages(ctl.log)
        assert summary["unrecorded_samples"] == 0 and summary["states_rejected"] == 0
        assert not [t for t in log.channels if other in t]
        assert all(m.topic.startswith(f"fleet/{fleet}/") or m.topic.startswith("/controller/")
                   for m in log.messages)
        for rid in (1, 2):
            sent = commands(log, fleet, rid)
            events = link_events(log, fleet, rid)
            counts = Counter(ev["event"] for ev in events)
            # same robot ids and seqs in both fleets: a crossed command would be a duplicate
            assert counts["duplicate"] == counts["stale"] == counts["rejected"] == 0, counts
            got = [ev["seq"] for ev in events if ev["event"] == "delayed"]
            assert len(got) == len(set(got)) and set(got) <= {c["seq"] for _, c in sent}
            assert len(got) >= len(sent) - 2  # the last stop round may land after the log closed
        assert all(a.alive() for a in agents.values())
