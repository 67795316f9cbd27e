"""Real time and virtual time are one code path (after Gymnasium's ``check_environments_match``).

The real-time runner (``RealtimeRun``: its Zenoh entities, its transport, the agents' own Zenoh
shell ``robot_agent.cli.AgentLoop``) is driven here by a virtual clock and an in-process stand-in
for Zenoh that delivers every put to the matching subscribers at once. On the same seed and a
lossy, delayed, duplicating link it must produce exactly the command stream of ``run_virtual``
(seq, stamp, v, w of every command of every robot), the same tick count and the same summary.
No process and no Zenoh session is started.
"""

from __future__ import annotations

import io
import math
from collections import defaultdict

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import REPO

from fleet.config import load_config
from fleet.log.layout import DIAGNOSTICS_TOPIC, EVENTS_TOPIC
from fleet.log.reader import FleetLog
from fleet.log.recorder import McapRecorder, read_messages
from fleet.log.runlog import McapRunLog
from fleet.net import wire
from fleet.net.samples import SampleQueue
from fleet.run.realtime import RealtimeRun, RunOptions
from fleet.run.virtual import VirtualClock, run_virtual, synthesize_log
from robot_agent.cli import AgentLoop
from robot_agent.core import build_core

LAB = REPO / "configs" / "lab.yaml"
LOSSY = {"downlink": {"delay_ms": 30.0, "jitter_ms": 10.0, "loss": 0.1, "duplicate": 0.3},
         "uplink": {"delay_ms": 20.0, "jitter_ms": 5.0, "loss": 0.1, "duplicate": 0.2}, "seed": 4}


# ------------------------------------------------------------------ an in-process Zenoh


def _matches(pattern: str, key: str) -> bool:
    a, b = pattern.split("/"), key.split("/")
    return len(a) == len(b) and all(x == "*" or x == y for x, y in zip(a, b))


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    def __init__(self, key: str, data: bytes, kind) -> None:
        self.key_expr, self.payload, self.kind = key, _Payload(data), kind


class _Entity:
    def __init__(self, on_undeclare=None) -> None:
        self._on_undeclare = on_undeclare

    def undeclare(self) -> None:
        if self._on_undeclare is not None:
            self._on_undeclare()
            self._on_undeclare = None


class Network:
    """Subscribers, publishers and liveliness tokens of every session, delivered synchronously."""

    def __init__(self) -> None:
        self.subscribers: list[tuple[str, object]] = []
        self.alive_subscribers: list[tuple[str, object]] = []
        self.tokens: list[str] = []

    def put(self, key: str, data: bytes) -> None:
        for pattern, callback in list(self.subscribers):
            if _matches(pattern, key):
                callback(_Sample(key, data, zenoh.SampleKind.PUT))

    def token(self, key: str, kind) -> None:
        for pattern, callback in list(self.alive_subscribers):
            if _matches(pattern, key):
                callback(_Sample(key, b"", kind))


class _Reply:
    def __init__(self, key: str) -> None:
        self.ok = _Sample(key, b"", zenoh.SampleKind.PUT)


class Session:
    """The parts of ``zenoh.Session`` the controller and the agents use."""

    def __init__(self, net: Network) -> None:
        self.net = net

    def zid(self) -> str:
        return f"{id(self):032x}"

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    def declare_keyexpr(self, key):
        return key

    def undeclare(self, keyexpr) -> None:
        pass

    def declare_subscriber(self, key, handler):
        if isinstance(handler, zenoh.handlers.FifoChannel):  # a channel the subscriber's owner drains
            queue: list = []
            entry = (key, queue.append)
            self.net.subscribers.append(entry)
            sub = _Entity(lambda: self.net.subscribers.remove(entry))
            sub.try_recv = lambda: queue.pop(0) if queue else None
            return sub
        entry = (key, handler)
        self.net.subscribers.append(entry)
        return _Entity(lambda: self.net.subscribers.remove(entry))

    def declare_publisher(self, key, **qos):
        publisher = _Entity()
        publisher.put = lambda data: self.net.put(key, data)
        return publisher

    def liveliness(self):
        return Liveliness(self.net)


class Liveliness:
    """``session.liveliness()``: tokens, and subscribers on them (with history)."""

    def __init__(self, net: Network) -> None:
        self.net = net

    def declare_token(self, key):
        self.net.tokens.append(key)
        self.net.token(key, zenoh.SampleKind.PUT)

        def gone():
            self.net.tokens.remove(key)
            self.net.token(key, zenoh.SampleKind.DELETE)

        return _Entity(gone)

    def get(self, key, timeout=None):
        return [_Reply(token) for token in self.net.tokens if _matches(key, token)]

    def declare_subscriber(self, key, callback, history=False):
        entry = (key, callback)
        self.net.alive_subscribers.append(entry)
        if history:
            for token in list(self.net.tokens):
                if _matches(key, token):
                    callback(_Sample(token, b"", zenoh.SampleKind.PUT))
        return _Entity(lambda: self.net.alive_subscribers.remove(entry))


class FollowerClock:
    """The agents' view of the virtual clock: the same time; their waits never advance it."""

    guard_s = 0.0

    def __init__(self, master: VirtualClock) -> None:
        self.master = master

    def now(self) -> float:
        return self.master.t

    def sleep_until(self, t: float) -> None:
        pass

    def wait(self, samples, timeout):
        return samples.drain()


class Agents:
    """``AgentProcesses`` in-process: the real agent shell (``AgentLoop``) on the stand-in Zenoh,
    stepped by the virtual clock's world whenever it has something to do."""

    def __init__(self, config, net: Network, world: World) -> None:
        self.config, self.net, self.world = config, net, world
        self.loops: list[AgentLoop] = []

    def __call__(self, *args, **kwargs) -> Agents:  # the factory RealtimeRun calls
        return self

    def start(self) -> dict[int, int]:
        """One agent per robot, as fleet-controller spawns them by default (run_virtual steps
        the whole fleet as one group: the check covers that grouping changes nothing)."""
        clock = FollowerClock(self.world.clock)
        for rid in self.config.robot_ids:
            loop = AgentLoop(Session(self.net), self.config.fleet_id, build_core(self.config, [rid], clock.now()), clock)
            loop.__enter__()
            self.loops.append(loop)
        self.world.loops = self.loops
        return dict.fromkeys(self.config.robot_ids, 0)

    def exited(self) -> dict[int, int]:
        return {}

    def terminate(self, grace_s: float, wait) -> dict[int, int]:
        for loop in self.loops:
            loop.__exit__(None, None, None)
        self.world.loops = []
        return dict.fromkeys(self.config.robot_ids, 0)


class World:
    """Advances the agent loops for the virtual clock: each steps at its next event, or at once
    when a sample waits in its queue."""

    def __init__(self) -> None:
        self.loops: list[AgentLoop] = []
        self.clock: VirtualClock | None = None

    def _next(self, loop: AgentLoop) -> float:
        if len(loop.queue):
            return self.clock.t
        return loop.core.next_event_time()

    def run_until(self, deadline: float, samples: SampleQueue | None) -> None:
        clock = self.clock
        while self.loops:
            t_next = min(self._next(loop) for loop in self.loops)
            if t_next > deadline:
                break
            if samples is not None and t_next > clock.t and len(samples):
                return
            clock.t = max(clock.t, t_next)
            for loop in self.loops:
                if self._next(loop) <= clock.t:
                    loop.step(0.0)
        if not (samples is not None and len(samples)) and deadline > clock.t:
            clock.t = deadline


# ------------------------------------------------------------------ the check


def _commands(contents, fleet_id: str, robot_ids) -> dict[int, list[tuple]]:
    out = defaultdict(list)
    for rid in robot_ids:
        for m in contents.topic(wire.cmd_key(fleet_id, rid)):
            c = msgpack.unpackb(m.data)
            out[rid].append((c["seq"], c["stamp"], c["v"], c["w"]))
    return dict(out)


def realtime_in_virtual_time(config, duration_s: float, path) -> dict:
    """RealtimeRun's own code path on the stand-in Zenoh and a virtual clock (its claim of the
    fleet takes the first ``runtime.claim_window_s``: the agents start then, as in :func:`virtual`)."""
    net, world = Network(), World()
    clock = VirtualClock(world, 0.0)
    agents = Agents(config, net, world)
    options = RunOptions(duration_s=duration_s, log_path=path, zenoh_conf=None, agent_connect="",
                         status=False, verbose=False)
    run = RealtimeRun(config, options, clock=clock, err=io.StringIO(),
                      open_session=lambda conf: Session(net), agent_processes=agents)
    result = run.run()
    assert result.exit_code == 0, result.message
    return result.summary


def virtual(config, **kwargs):
    """run_virtual with its agents starting when the real-time path's do (after the claim)."""
    return run_virtual(config, t_start=config.runtime.claim_window_s, **kwargs)


def virtual_run_logged(config, duration_s: float, path) -> dict:
    with McapRecorder(path, config_text=config.source_text, flush_interval_s=None) as rec:
        run = virtual(config, duration_s=duration_s, sink=McapRunLog(rec, config.fleet_id, config.robot_ids))
    return run.summary()


@pytest.fixture(scope="module")
def lossy():
    config = load_config(LAB)
    return config.with_overrides(network=LOSSY)


def test_realtime_path_in_virtual_time_sends_exactly_the_virtual_runs_commands(lossy, tmp_path):
    rt_summary = realtime_in_virtual_time(lossy, 5.0, tmp_path / "rt.mcap")
    vt_summary = virtual_run_logged(lossy, 5.0, tmp_path / "vt.mcap")
    rt, vt = read_messages(tmp_path / "rt.mcap"), read_messages(tmp_path / "vt.mcap")
    rt_cmds = _commands(rt, lossy.fleet_id, lossy.robot_ids)
    vt_cmds = _commands(vt, lossy.fleet_id, lossy.robot_ids)
    for rid in lossy.robot_ids:  # every command: seq, stamp, v, w, to the bit
        assert len(rt_cmds[rid]) == 50 + 2  # 50 ticks and the 2 stop rounds
        assert rt_cmds[rid] == vt_cmds[rid], rid
    # the link really lost, delayed and duplicated (so the streams had room to differ)
    events = [e["event"] for rid in lossy.robot_ids
              for e in wire.link_events(m.data for m in rt.topic(wire.link_key(lossy.fleet_id, rid)))]
    assert events.count("dropped") > 0 and events.count("duplicate") > 0
    assert len(rt.topic(DIAGNOSTICS_TOPIC)) == len(vt.topic(DIAGNOSTICS_TOPIC)) == 50
    for key in ("ticks", "worst_margin", "max_error", "min_error", "final_error", "final_state", "violations",
                "delivery_ratio", "settling_time_s"):
        assert rt_summary[key] == vt_summary[key], key


def test_five_seconds_are_fifty_ticks_in_every_mode(lossy, tmp_path):
    vt = run_virtual(lossy, duration_s=5.0)
    syn = FleetLog(read_messages(synthesize_log(tmp_path / "syn.mcap", lossy, duration_s=5.0)))
    rt = realtime_in_virtual_time(lossy, 5.0, tmp_path / "rt.mcap")
    assert vt.ticks == vt.summary()["ticks"] == 50
    assert syn.summary()["ticks"] == len(syn.diagnostics) == 50
    assert rt["ticks"] == 50
    for summary in (vt.summary(), syn.summary(), rt):
        assert math.isclose(summary["duration_s"], 5.0, abs_tol=1e-9)


def test_delivery_ratio_counts_a_duplicated_command_once(tmp_path):
    config = load_config(LAB).with_overrides(network={"downlink": {"duplicate": 0.5}, "uplink": {"duplicate": 0.5},
                                                      "seed": 2})
    vt = virtual(config, duration_s=5.0)
    counters = vt.agent_counters
    copies = sum(c["delivered"] for c in counters.values())
    sent = sum(vt.digest.links[rid].sent for rid in config.robot_ids)
    assert copies > 1.3 * sent  # half the commands arrived twice ...
    assert vt.delivery_ratio == pytest.approx(1.0, abs=0.02)  # ... and count once (in flight at the end: < 1)
    assert vt.delivery_ratio <= 1.0
    rt = realtime_in_virtual_time(config, 5.0, tmp_path / "rt.mcap")
    assert rt["delivery_ratio"] == vt.delivery_ratio


def test_the_check_catches_a_change_of_the_start_rule_in_one_runner(lossy, tmp_path):
    """The equivalence test can fail: the same comparison with the virtual run's controller
    starting one period later (a start rule changed in one runner only) differs."""
    realtime_in_virtual_time(lossy, 3.0, tmp_path / "rt.mcap")
    with McapRecorder(tmp_path / "vt.mcap", config_text=lossy.source_text, flush_interval_s=None) as rec:
        virtual(lossy, duration_s=3.0, start_delay_s=0.15, sink=McapRunLog(rec, lossy.fleet_id, lossy.robot_ids))
    rt = _commands(read_messages(tmp_path / "rt.mcap"), lossy.fleet_id, lossy.robot_ids)
    vt = _commands(read_messages(tmp_path / "vt.mcap"), lossy.fleet_id, lossy.robot_ids)
    assert any(rt[rid] != vt[rid] for rid in lossy.robot_ids)
    assert not np.allclose([c[2] for c in rt[1]], [c[2] for c in vt[1]])


@pytest.mark.parametrize("policy", ["stop", "hold"])
def test_the_breach_policy_and_the_stop_confirmation_are_the_same_in_both_paths(lossy, tmp_path, policy):
    """runtime.on_breach lives in the shared loop: on a scene that breaches (a heading envelope
    that shrinks faster than the robots turn), both paths hold the same robots at the same ticks,
    send the same commands to the bit, and confirm the stop at the same instant."""
    raw = dict(lossy.raw)
    ppc = {**raw["controller"]["fixed_time_ppc"], "beta_theta": {"initial": 1.0, "final": 0.1, "rate": 2.0}}
    raw["controller"] = {**raw["controller"], "fixed_time_ppc": ppc}
    raw["runtime"] = {**dict(raw.get("runtime") or {}), "on_breach": policy}
    config = lossy.with_overrides(**raw)
    rt_summary = realtime_in_virtual_time(config, 5.0, tmp_path / "rt.mcap")
    vt_summary = virtual_run_logged(config, 5.0, tmp_path / "vt.mcap")
    rt, vt = read_messages(tmp_path / "rt.mcap"), read_messages(tmp_path / "vt.mcap")
    assert _commands(rt, config.fleet_id, config.robot_ids) == _commands(vt, config.fleet_id, config.robot_ids)

    def responses(contents):
        evs = [m.decode() for m in contents.topic(EVENTS_TOPIC)]
        return ([(e["tick"], e["robots"]) for e in evs if e["event"] == "breach_response"],
                [(e["t"], e["confirmed"], e["unconfirmed"]) for e in evs if e["event"] == "stops_confirmed"])

    assert responses(rt) == responses(vt) and responses(rt)[0] and responses(rt)[1][0][1]
    for key in ("stopped_by", "on_breach", "breach_response", "stops_confirmed", "stop_confirm_s", "ticks"):
        assert rt_summary[key] == vt_summary[key], key
    assert rt_summary["stopped_by"] == "breach"
