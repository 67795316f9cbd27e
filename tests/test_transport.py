"""fleet.net.transport: Zenoh configuration precedence, CLI options (and what reaches spawned agents),
callback-free queues."""

from __future__ import annotations

import argparse
import collections
import json
import subprocess
import sys
import time

import pytest
import zenoh
from conftest import free_port, loopback_zenoh_config, run_python, write_config

from fleet.cli import controller as controller_cli
from fleet.errors import ConfigError
from fleet.net.samples import Received, SampleQueue, WallClock
from fleet.net.transport import (
    REALTIME_QOS,
    ChannelQueue,
    add_zenoh_args,
    declare_realtime_publisher,
    declare_record_publisher,
    has_endpoints,
    zenoh_config,
    zenoh_config_from_args,
)
from fleet.run.agents import AgentProcesses
from robot_agent import cli as agent_cli


def _get(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_defaults_no_scouting_explicit_endpoints():
    conf = zenoh_config(connect=["tcp/127.0.0.1:7447"])
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "scouting/gossip/enabled") is False
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "listen/endpoints") == []
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert has_endpoints(conf)
    assert not has_endpoints(zenoh_config())


def test_extra_passes_through_and_cli_endpoints_win():
    extra = {"mode": "client", "connect": {"endpoints": ["tcp/10.0.0.1:7447"]},
             "transport": {"unicast": {"max_links": 2}}, "scouting": {"multicast": {"enabled": True}}}
    conf = zenoh_config(connect=["tcp/127.0.0.1:1"], extra=extra)
    assert _get(conf, "mode") == "client"
    assert _get(conf, "transport/unicast/max_links") == 2
    assert _get(conf, "scouting/multicast/enabled") is True  # explicit setting kept
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:1"]


def test_config_file_beats_extra(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text("{ mode: 'client', transport: { unicast: { max_links: 3 } }, // comment\n }")
    conf = zenoh_config(listen=["tcp/127.0.0.1:2"], extra={"transport": {"unicast": {"max_links": 2}},
                                                           "mode": "peer"}, config_file=path)
    assert _get(conf, "mode") == "client"
    assert _get(conf, "transport/unicast/max_links") == 3
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:2"]


def test_bad_settings_raise_config_error(tmp_path):
    with pytest.raises(ConfigError, match=r"^zenoh\.bogus\.key: not accepted by Zenoh"):
        zenoh_config(extra={"bogus": {"key": 1}})
    with pytest.raises(ConfigError, match=r"^--zenoh-config: cannot load"):
        zenoh_config(config_file=tmp_path / "missing.json5")


def test_add_zenoh_args():
    parser = add_zenoh_args(argparse.ArgumentParser())
    args = parser.parse_args(["--connect", "tcp/127.0.0.1:1", "tcp/127.0.0.1:2", "--listen", "tcp/127.0.0.1:3",
                              "--connect", "tcp/127.0.0.1:4"])
    assert args.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2", "tcp/127.0.0.1:4"]
    assert args.listen == ["tcp/127.0.0.1:3"] and args.zenoh_config is None
    conf = zenoh_config_from_args(args)
    assert _get(conf, "connect/endpoints") == args.connect


def test_no_listen_overrides_every_listen_setting(tmp_path):
    """robot-agent --no-listen (what fleet-controller gives the agents it spawns): a listen
    endpoint from --zenoh-config or the zenoh block is the controller's, never the agent's."""
    path = tmp_path / "z.json5"
    path.write_text('{ listen: { endpoints: ["tls/localhost:7447"] }, transport: { unicast: { max_links: 3 } } }')
    parser = agent_cli.build_parser()
    args = parser.parse_args(["--config", "c.yaml", "--id", "1", "--zenoh-config", str(path), "--no-listen",
                              "--connect", "tls/localhost:7447"])
    conf = zenoh_config_from_args(args, extra={"listen": {"endpoints": ["tcp/127.0.0.1:1"]}})
    assert _get(conf, "listen/endpoints") == [] and _get(conf, "connect/endpoints") == ["tls/localhost:7447"]
    assert _get(conf, "transport/unicast/max_links") == 3
    assert _get(zenoh_config_from_args(parser.parse_args(["--config", "c.yaml", "--id", "1", "--zenoh-config",
                                                          str(path)])), "listen/endpoints") == ["tls/localhost:7447"]
    with pytest.raises(ConfigError, match=r"^--no-listen: not with --listen"):
        zenoh_config_from_args(parser.parse_args(["--config", "c.yaml", "--id", "1", "--no-listen",
                                                  "--listen", "tcp/127.0.0.1:1"]))


def _prepare(tmp_path, *argv: str):
    config = write_config(tmp_path)
    return controller_cli.prepare(controller_cli.build_parser().parse_args(["--config", str(config), *argv]))[1]


def test_spawned_agents_get_the_controllers_zenoh_settings(tmp_path):
    """fleet-controller --zenoh-config X: the agents it spawns read X too, in its session mode,
    listen nowhere and connect to its listen endpoint; as a client (through a router) they
    connect where it connects. --agent-zenoh-config replaces X for them, {id} per robot."""
    own = tmp_path / "controller.json5"
    own.write_text('{ listen: { endpoints: ["tcp/0.0.0.0:7611"] } }')
    opts = _prepare(tmp_path, "--zenoh-config", str(own))
    assert (opts.agent_zenoh_config, opts.agent_zenoh_mode, opts.agent_connect) == (str(own), "peer", "tcp/127.0.0.1:7611")
    agents = AgentProcesses(tmp_path / "c.yaml", [1, 2], opts.agent_connect, parent_pid=1,
                            zenoh_config=opts.agent_zenoh_config, zenoh_mode=opts.agent_zenoh_mode)
    cmd = agents.command(2)
    assert cmd[cmd.index("--zenoh-config") + 1] == str(own) and cmd[cmd.index("--zenoh-mode") + 1] == "peer"
    assert cmd[cmd.index("--connect") + 1] == "tcp/127.0.0.1:7611" and "--no-listen" in cmd and "--listen" not in cmd
    # no file: the agents get none (as before), and still never listen
    opts = _prepare(tmp_path)
    assert opts.agent_zenoh_config is None and opts.agent_connect.startswith("tcp/127.0.0.1:")
    assert "--zenoh-config" not in AgentProcesses("c.yaml", [1], opts.agent_connect).command(1)

    # a client controller (the file says so) spawns clients of the same router, each robot its own login
    client = tmp_path / "client.json5"
    client.write_text('{ mode: "client", connect: { endpoints: ["tls/router.lab:7447"] } }')
    for rid in (1, 2, 3):
        login = {"transport": {"auth": {"usrpwd": {"user": f"robot{rid}", "password": "pw"}}}}
        (tmp_path / f"robot{rid}.json5").write_text(json.dumps(login))
    template = str(tmp_path / "robot{id}.json5")
    opts = _prepare(tmp_path, "--zenoh-config", str(client), "--agent-zenoh-config", template)
    assert (opts.agent_zenoh_mode, opts.agent_connect, opts.listen) == ("client", "tls/router.lab:7447", ())
    agents = AgentProcesses("c.yaml", [1, 2, 3], opts.agent_connect, zenoh_config=opts.agent_zenoh_config,
                            zenoh_mode=opts.agent_zenoh_mode)
    files = [(c := agents.command(rid))[c.index("--zenoh-config") + 1] for rid in (1, 2, 3)]
    assert files == [str(tmp_path / f"robot{rid}.json5") for rid in (1, 2, 3)]
    opts = _prepare(tmp_path, "--zenoh-mode", "client", "--connect", "tcp/10.0.0.2:7447")
    assert (opts.agent_connect, opts.agent_zenoh_mode) == ("tcp/10.0.0.2:7447", "client")


@pytest.mark.parametrize("argv, match", [
    (["--no-spawn", "--listen", "tcp/127.0.0.1:1", "--agent-zenoh-config", "a.json5"],
     r"^--agent-zenoh-config: only for the agents fleet-controller spawns"),
    (["--agent-zenoh-config", "robot{id}.json5", "--robots-per-agent", "2"], r"^--agent-zenoh-config: \{id\} names one"),
    (["--agent-zenoh-config", "missing{id}.json5"], r"^--agent-zenoh-config: cannot load .*missing1\.json5"),
    (["--zenoh-mode", "client"], r"^--connect: a client controller's spawned agents connect where it connects"),
])
def test_agent_zenoh_config_usage_errors(tmp_path, argv, match):
    with pytest.raises(ConfigError, match=match):
        _prepare(tmp_path, *argv)


def test_sample_queue_never_blocks_when_full():
    q = SampleQueue(maxsize=2)
    for k in range(5):
        q.put(Received("cmd", "k", float(k), b"x"))
    assert len(q) == 2 and q.dropped == 3
    assert [r.t for r in q.drain()] == [0.0, 1.0]
    t0 = time.monotonic()
    assert q.get(0.05) is None and time.monotonic() - t0 < 1.0
    assert q.get(0) is None


def test_sample_queue_backlog_is_the_oldest_waiting_samples_age():
    q = SampleQueue()
    assert q.backlog_s(10.0) == 0.0  # none waits
    q.put(Received("state", "k", 9.5, b"a"))
    q.put(Received("state", "k", 9.8, b"b"))
    assert q.backlog_s(10.0) == pytest.approx(0.5)
    q.get(0)
    assert q.backlog_s(10.0) == pytest.approx(0.2)
    q.drain()
    assert q.backlog_s(10.0) == 0.0


def test_wall_clock_is_unix_time():
    assert WallClock().now() == pytest.approx(time.time(), abs=0.1)


class _TwoRobots:
    """The part of a core an AgentLoop declares its entities from."""

    robot_ids = (1, 2)


@pytest.mark.process
def test_an_agents_link_batches_block_on_congestion_and_its_states_drop():
    """A link batch lost on a full transmit queue loses its events for good (1,000 robots on
    perfect links: a few percent of the batches, a delivery ratio of 0.96-0.99): an agent's link
    publishers block; its state publishers drop (a late state is worse than a lost one). A burst
    through the record QoS arrives whole, in order."""
    from fleet.net import wire

    port = free_port()
    with zenoh.open(loopback_zenoh_config(listen_port=port)) as a, \
            zenoh.open(loopback_zenoh_config(connect_ports=[port])) as b:
        with agent_cli.AgentLoop(b, "f", _TwoRobots()) as loop:
            for rid in (1, 2):
                assert loop._publishers[rid, wire.LINK].congestion_control == zenoh.CongestionControl.BLOCK
                assert loop._publishers[rid, wire.STATE].congestion_control == zenoh.CongestionControl.DROP
        q = SampleQueue(maxsize=1 << 16)
        subs = [a.declare_subscriber("t/link", q.callback("link"))]
        pub = declare_record_publisher(b, "t/link")
        deadline = time.monotonic() + 5.0
        while q.get(0.05) is None:  # wait for the route
            pub.put(b"warmup")
            assert time.monotonic() < deadline
        time.sleep(0.2)
        q.drain()
        n, body = 20_000, bytes(600)
        for k in range(n):  # 12 MB at once, much more than a transmit queue holds
            pub.put(k.to_bytes(4, "big") + body)
        got = []
        deadline = time.monotonic() + 20.0
        while len(got) < n and time.monotonic() < deadline:
            item = q.get(0.5)
            if item is not None:
                got.append(int.from_bytes(item.payload[:4], "big"))
        assert got == list(range(n))
        for sub in subs:
            sub.undeclare()


@pytest.mark.process
def test_pub_sub_over_loopback_with_queues():
    port = free_port()
    with zenoh.open(loopback_zenoh_config(listen_port=port)) as a, \
            zenoh.open(loopback_zenoh_config(connect_ports=[port])) as b:
        q = SampleQueue()
        subs = [a.declare_subscriber("t/cmd", q.callback("cmd"))]
        pub = declare_realtime_publisher(b, "t/cmd")
        assert pub.priority == REALTIME_QOS["priority"]
        assert pub.congestion_control == zenoh.CongestionControl.DROP
        deadline = time.monotonic() + 5.0
        while q.get(0.05) is None:  # wait for the route
            pub.put(b"warmup")
            assert time.monotonic() < deadline
        q.drain()
        pub.put(b"hello")
        item = q.get(2.0)
        assert item is not None and item.payload == b"hello" and item.tag == "cmd" and item.key == "t/cmd"
        assert item.t == pytest.approx(time.time(), abs=1.0)
        for k in range(20):  # a burst arrives whole, in order, through the clock's wait
            pub.put(str(k).encode())
        got = []
        deadline = time.monotonic() + 2.0
        while len(got) < 20 and time.monotonic() < deadline:
            got.extend(WallClock().wait(q, 0.5))
        assert [item.payload for item in got] == [str(k).encode() for k in range(20)]
        for sub in subs:
            sub.undeclare()


@pytest.mark.process
def test_channel_queue_drains_every_subscriber_in_order():
    """Two wildcard subscribers on FIFO channels plus samples put from another thread: every
    sample comes out once, tagged, in per-key order, with the drain's clock reading; a wait on an
    empty queue ends at its timeout with nothing."""
    import threading

    port = free_port()
    with zenoh.open(loopback_zenoh_config(listen_port=port)) as a, \
            zenoh.open(loopback_zenoh_config(connect_ports=[port])) as b:
        q = ChannelQueue(WallClock())
        keys = [a.declare_keyexpr(f"t/robot/{k}/state") for k in range(3)]  # as FleetSession does
        subs = [q.subscribe(a, "t/robot/*/state", "state"), q.subscribe(a, "t/robot/*/link", "link")]
        pubs = {(k, leaf): b.declare_publisher(f"t/robot/{k}/{leaf}") for k in range(3) for leaf in ("state", "link")}
        deadline = time.monotonic() + 5.0
        while q.get(0.05) is None:  # wait for the routes
            pubs[0, "state"].put(b"warmup")
            assert time.monotonic() < deadline
        time.sleep(0.2)
        q.drain()
        t0 = time.time()
        for n in range(200):
            for (k, leaf), pub in pubs.items():
                pub.put(f"{leaf}{k}:{n}".encode())
        threading.Thread(target=lambda: q.put(Received("alive", "t/robot/9/alive", 1.0, b""))).start()
        got, slices = [], []
        deadline = time.monotonic() + 5.0
        while len(got) < 1201 and time.monotonic() < deadline:
            time.sleep(0.05)  # let a backlog build, as a busy loop would
            chunk = WallClock().wait(q, 0.2)
            slices.append(len(chunk))
            got.extend(chunk)
        assert len(got) == 1201 and len(q) == 0
        # a backlog comes out in slices (the loop looks at its schedule between): a wait's first
        # sample and one drain of at most `batch`
        assert max(slices) <= q.batch + 1 and len(slices) >= -(-1201 // (q.batch + 1))
        assert sum(item.tag == "alive" for item in got) == 1
        for (k, leaf) in pubs:
            mine = [item for item in got if item.key == f"t/robot/{k}/{leaf}"]
            assert [item.payload for item in mine] == [f"{leaf}{k}:{n}".encode() for n in range(200)]
            assert all(item.tag == leaf and t0 - 0.01 <= item.t <= time.time() for item in mine)
        t = time.monotonic()
        assert q.get(0.1) is None and time.monotonic() - t >= 0.09
        q.clear()
        for sub in subs:
            sub.undeclare()
        for ke in keys:
            a.undeclare(ke)



class _FakeFifo:
    """A subscriber's FIFO channel: ``try_recv`` hands out what was put, then None."""

    class _Sample:
        def __init__(self, key: str, payload: bytes) -> None:
            self.key_expr = key
            self.payload = self

        def to_bytes(self) -> bytes:
            return self._bytes

    def __init__(self, key: str, n: int) -> None:
        self.samples = []
        for k in range(n):
            sample = self._Sample(key, str(k).encode())
            sample._bytes = str(k).encode()
            self.samples.append(sample)
        self.samples.reverse()

    def try_recv(self):
        return self.samples.pop() if self.samples else None


class _FakeSession:
    def __init__(self, backlog: dict[str, int]) -> None:
        self.backlog = backlog

    def declare_subscriber(self, key, handler):
        return _FakeFifo(key, self.backlog[key])


def test_channel_queue_drains_every_channel_of_a_backlog_in_turn():
    """A backlog of states bigger than a slice does not starve the other channels (a full
    channel holds Zenoh back, and then no state comes in either): every slice holds its share
    of each channel that has samples; an empty channel leaves its room to the others."""
    session = _FakeSession({"state": 5000, "truth": 5000, "link": 40})
    q = ChannelQueue(WallClock(), batch=256)
    for leaf in ("state", "truth", "link"):
        q.subscribe(session, leaf, leaf)
    slices = [q.drain() for _ in range(6)]
    for chunk in slices:
        tags = [item.tag for item in chunk]
        assert len(chunk) == 256
        assert tags.count("state") >= 85 and tags.count("truth") >= 85
    assert sum(item.tag == "link" for chunk in slices for item in chunk) == 40  # all out in the first slices
    # per channel, in order
    states = [item.payload for chunk in slices for item in chunk if item.tag == "state"]
    assert states == [str(k).encode() for k in range(len(states))]
    # once the link channel is empty, states and truths share whole slices
    later = q.drain()
    assert len(later) == 256 and {item.tag for item in later} == {"state", "truth"}
    while len(q.drain()) == 256:
        pass
    assert len(q) == 0


class _StepClock:
    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t


def test_channel_queue_backlog_is_the_time_since_it_last_emptied_every_channel():
    """A pull that takes fewer samples than its room emptied every channel: caught up (backlog
    0 then); pulls that fill their slice from a standing backlog leave the time since growing."""
    session = _FakeSession({"state": 600, "truth": 10})
    clock = _StepClock()
    q = ChannelQueue(clock, batch=256)
    q.subscribe(session, "state", "state")
    q.subscribe(session, "truth", "truth")
    assert q.backlog_s(clock.t) == 0.0  # nothing pulled yet
    clock.t = 100.0
    assert len(q.drain()) == 256  # 610 waiting: a full slice, not caught up
    clock.t = 100.2
    assert len(q.drain()) == 256
    assert q.backlog_s(100.4) == pytest.approx(0.4)  # never caught up: behind since the first pull
    clock.t = 100.5
    assert len(q.drain()) == 610 - 512  # the rest: every channel empty at 100.5
    assert q.backlog_s(100.5) == 0.0 and q.backlog_s(100.7) == pytest.approx(0.2)
    clock.t = 100.7
    assert q.drain() == [] and q.backlog_s(100.7) == 0.0  # an empty pull is caught up too


def test_channel_queue_stall_is_the_longest_time_without_a_look_since_it_was_last_caught_up():
    """Pulls every 10 ms through a backlog: behind, but never stalled for longer than 10 ms; a
    loop that does not look for 0.9 s is stalled that long, also after it looks again, until a
    pull empties every channel."""
    session = _FakeSession({"state": 3000})
    clock = _StepClock()
    q = ChannelQueue(clock, batch=256)
    q.subscribe(session, "state", "state")
    assert q.stalled_s(clock.t) == 0.0  # no look yet
    for k in range(4):  # 100.00 .. 100.03: slices of a standing backlog
        clock.t = 100.0 + 0.01 * k
        assert len(q.drain()) == 256
    assert q.backlog_s(100.03) == pytest.approx(0.03) and q.stalled_s(100.03) == pytest.approx(0.01)
    assert q.stalled_s(100.05) == pytest.approx(0.02)  # now counts as a look
    clock.t = 100.93  # no look for 0.9 s
    assert q.stalled_s(clock.t) == pytest.approx(0.9)
    assert len(q.drain()) == 256
    clock.t = 100.94
    assert len(q.drain()) == 256  # looking again every 10 ms: the stall stays on record ...
    assert q.stalled_s(100.94) == pytest.approx(0.9) and q.backlog_s(100.94) == pytest.approx(0.94)
    while len(q.drain()) == 256:
        clock.t += 0.01
    assert q.stalled_s(clock.t) == 0.0 and q.backlog_s(clock.t) == 0.0  # ... until it is caught up

def test_sample_queue_loses_no_wake_up_between_threads():
    """A producer thread against a consumer that waits whenever the queue looks empty: every
    sample arrives, in order, and a full queue counts what it drops instead of blocking."""
    import threading

    q = SampleQueue(maxsize=1 << 20)
    n = 50_000

    def produce():
        for k in range(n):
            q.put(Received("state", "k", float(k), b"x"))
            if k % 997 == 0:
                time.sleep(0.0005)  # let the consumer catch up and go to sleep on an empty queue

    t = threading.Thread(target=produce)
    t.start()
    got = []
    deadline = time.monotonic() + 30
    while len(got) < n and time.monotonic() < deadline:
        first = q.get(0.5)
        if first is not None:
            got.append(first.t)
            got.extend(item.t for item in q.drain())
    t.join()
    assert got == [float(k) for k in range(n)]
    small = SampleQueue(maxsize=3)
    for k in range(5):
        small.put(Received("state", "k", float(k), b"x"))
    assert small.dropped == 2 and [i.t for i in small.drain()] == [0.0, 1.0, 2.0]


def test_streaming_gc_is_set_by_the_outermost_block_and_restored_by_the_last_to_leave():
    # a virtual run inside a sweep's thread and another beside it: overlapping blocks leave the
    # collector as it was found, frozen objects back in its scans
    import gc
    import threading

    from fleet.net.samples import STREAMING_GC_THRESHOLD, streaming_gc

    before = gc.get_threshold()
    try:
        gc.set_threshold(700, 10, 10)
        entered, leave = threading.Event(), threading.Event()

        def other():
            with streaming_gc():
                entered.set()
                leave.wait(10)

        thread = threading.Thread(target=other)
        with streaming_gc():
            assert gc.get_threshold() == STREAMING_GC_THRESHOLD and gc.get_freeze_count() > 0
            thread.start()
            assert entered.wait(10)
        assert gc.get_threshold() == STREAMING_GC_THRESHOLD  # the other block still runs
        leave.set()
        thread.join(10)
        assert gc.get_threshold() == (700, 10, 10) and gc.get_freeze_count() == 0
        with pytest.raises(RuntimeError), streaming_gc():
            raise RuntimeError
        assert gc.get_threshold() == (700, 10, 10) and gc.get_freeze_count() == 0
    finally:
        gc.set_threshold(*before)


def test_a_real_time_loop_runs_with_a_short_switch_interval():
    """Inside, the interpreter hands the GIL over within LOOP_SWITCH_S (never longer than it was);
    the previous interval comes back on exit, an exception's too."""
    import sys

    from fleet.net.samples import LOOP_SWITCH_S, loop_switch_interval

    before = sys.getswitchinterval()
    try:
        sys.setswitchinterval(0.005)
        with loop_switch_interval():
            assert sys.getswitchinterval() == pytest.approx(LOOP_SWITCH_S, abs=2e-6)
        assert sys.getswitchinterval() == pytest.approx(0.005, abs=2e-6)
        sys.setswitchinterval(0.0002)  # already shorter: kept
        with pytest.raises(RuntimeError), loop_switch_interval():
            assert sys.getswitchinterval() == pytest.approx(0.0002, abs=2e-6)
            raise RuntimeError
        assert sys.getswitchinterval() == pytest.approx(0.0002, abs=2e-6)
    finally:
        sys.setswitchinterval(before)


_HEAP_CHURN = r"""
import ctypes, json, sys

libc = ctypes.CDLL(None)
libc.sbrk.restype = ctypes.c_void_p
libc.sbrk.argtypes = [ctypes.c_long]


def memory_map():
    with open("/proc/self/maps") as f:
        return sum(1 for _ in f), libc.sbrk(0)


def changes(rounds=30):
    # a loop's allocations: 3 MiB in 100 KiB blocks, made and freed; the process's memory map
    # looked at before, while they live, and after
    n = 0
    for _ in range(rounds):
        before = memory_map()
        blocks = [bytearray(100 << 10) for _ in range(30)]
        during = memory_map()
        del blocks
        n += len({before, during, memory_map()}) > 1
    return n


default = changes()  # before any import: glibc's thresholds move with what was freed so far
from fleet.net.samples import keep_heap

applied = keep_heap()
changes(1)  # the first block grows the heap once
print(json.dumps({"default": default, "applied": applied, "kept": changes()}))
"""


@pytest.mark.process
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt and /proc: Linux")
def test_a_kept_heap_serves_a_loops_blocks_without_changing_the_memory_map():
    proc = run_python(_HEAP_CHURN, stdout=subprocess.PIPE, text=True)
    out, _ = proc.communicate(timeout=60)
    got = json.loads(out)
    assert got["applied"] is True
    assert got["default"] == 30  # glibc's defaults: the heap grown and trimmed back every time
    assert got["kept"] == 0


_THREAD_STATES = r"""
import collections, json, sys, threading, time
import zenoh
sys.path.insert(0, "tests")
from conftest import free_port, loopback_zenoh_config, wait_until
from fleet.net.transport import declare_queue_subscriber

local = threading.local()
seen = collections.defaultdict(list)


def callback(name):
    def on_sample(sample):
        local.calls = getattr(local, "calls", 0) + 1  # survives only while the thread state does
        seen[name].append((threading.get_ident(), local.calls))
    return on_sample


port = free_port()
with zenoh.open(loopback_zenoh_config(listen_port=port)) as receiver, \
        zenoh.open(loopback_zenoh_config(connect_ports=[port])) as sender:
    plain = receiver.declare_subscriber("t/plain", zenoh.handlers.Callback(callback("plain"), indirect=False))
    kept = declare_queue_subscriber(receiver, "t/kept", callback("kept"))
    for name in ("plain", "kept"):  # the plain subscriber first: a kept state would carry over to it
        assert wait_until(lambda: (sender.put(f"t/{name}", b"") or seen[name]), 10, 0.05)
        before = len(seen[name])
        for _ in range(30):
            sender.put(f"t/{name}", b"")
            time.sleep(0.005)
        assert wait_until(lambda: len(seen[name]) >= before + 30, 10)
    plain.undeclare()
    kept.undeclare()
print(json.dumps({k: v for k, v in seen.items()}))
"""


@pytest.mark.process
def test_zenoh_threads_keep_their_python_thread_state_from_one_sample_to_the_next():
    # a callback on a Zenoh thread gets a new Python thread state for every sample (its
    # thread-local data gone each time); declare_queue_subscriber's keeps it
    proc = run_python(_THREAD_STATES, stdout=subprocess.PIPE, text=True)
    out, _ = proc.communicate(timeout=60)
    seen = json.loads(out)
    assert len(seen["plain"]) >= 30 and {calls for _, calls in seen["plain"]} == {1}
    per_thread = collections.defaultdict(list)
    for ident, calls in seen["kept"]:
        per_thread[ident].append(calls)
    assert all(calls == list(range(1, len(calls) + 1)) for calls in per_thread.values())
    assert sum(len(c) for c in per_thread.values()) >= 30 and max(len(c) for c in per_thread.values()) >= 10
