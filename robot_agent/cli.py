"""``robot-agent``: emulated AmigoBots (firmware + Wi-Fi link), one or many per process, or a
real ARCOS robot (``--backend arcos``), over Zenoh.

::

    robot-agent --config FILE (--id ID | --ids LIST) [--connect EP ...] [--listen EP ... | --no-listen]
                [--zenoh-config FILE] [--zenoh-mode peer|client] [--parent-pid PID] [--verbose]
                [--backend emulated|arcos] [--arcos tcp:HOST:PORT|serial:DEVICE[@BAUD]]
                [--emulate-network]

The process is a thin shell around :class:`robot_agent.core.AgentCore` (pure logic, explicit
time): Zenoh callbacks only stamp and enqueue samples (commands, the e-stop, and the controllers'
liveliness tokens ``fleet/{fleet}/controller/*``, whose going away releases the robots that obeyed
that controller); one loop feeds them to the core with
their receive times, advances the core to the wall clock and publishes what it returns.
Several robots can share a process: ``--ids 1-50`` (or ``1,3,5-7``) runs one core for the
group, stepped as arrays on one timer, with each robot's own key expressions, liveliness token
and link streams (seeded per robot id: the same robot behaves the same in any group).

With ``--backend arcos`` (the default for a robot whose configuration entry has ``arcos:``) the
process drives one robot that speaks ARCOS (an AmigoBot on a serial line or behind a serial
bridge, MobileSim, ``amigobot-sim``) through :class:`robot_agent.bridge.ArcosBridgeCore`: the
same key expressions and messages, no firmware model, and no Wi-Fi emulation unless
``--emulate-network`` or the entry's ``emulate_network: true`` asks for it. The link is
``--arcos`` or the entry's ``arcos:``. :class:`ArcosAgentLoop` is its shell
(:mod:`robot_agent.arcos_agent`: the handshake before Zenoh sees the agent, a reader thread).

It stops its robot and exits 0 on SIGINT/SIGTERM, and also when ``--parent-pid`` is given and
that process has gone (a controller killed with SIGKILL leaves no agent running). Exit 2: bad
usage or configuration (one line on stderr); exit 3: a runtime fault (Zenoh cannot start; the
robot link cannot be opened, does not answer, closes or goes silent).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from emulator.arcos import parse_link_spec
from fleet.cli.common import OneLineParser, run_command
from fleet.config import FleetConfig, load_config
from fleet.errors import ConfigError, RuntimeFault
from fleet.idlist import format_id_list, parse_id_list
from fleet.net import wire
from fleet.net.samples import Clock, Received, SampleQueue, StopFlag, WallClock, keep_heap, stop_on_signals, streaming_gc
from fleet.net.transport import (
    add_zenoh_args,
    declare_queue_subscriber,
    declare_realtime_publisher,
    declare_record_publisher,
    has_endpoints,
    zenoh_config_from_args,
    zenoh_error_text,
)
from robot_agent.arcos_agent import TAG_LINK_LOST, TAG_ROBOT, LinkReader, connect_robot, lost_link, write_output
from robot_agent.arcos_client import Link, open_link
from robot_agent.bridge import ArcosBridgeCore, build_bridge
from robot_agent.core import AgentCore, build_core

#: Longest wait on the sample queue [s]: bounds how late a signal or parent loss is seen.
MAX_WAIT_S = 0.1
#: How often the parent process is checked [s].
PARENT_POLL_S = 0.2

PROG = "robot-agent"
TAG_CMD = "cmd"
TAG_ESTOP = "estop"
TAG_CTL_UP = "controller_up"
TAG_CTL_GONE = "controller_gone"
BACKENDS = ("emulated", "arcos")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Emulated AmigoBots (firmware and Wi-Fi link) driven over Zenoh: one per "
                    "process (--id), or several on one session (--ids).",
    )
    parser.add_argument("--config", required=True, metavar="FILE", help="fleet configuration (YAML)")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--id", type=int, metavar="ID", help="robot id in the configuration")
    which.add_argument("--ids", type=_id_list, metavar="LIST",
                       help="several robots in this process, one Zenoh session: ids and inclusive "
                            "ranges, comma-separated, e.g. 1-50 or 1,3,5-7")
    parser.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                        help="exit (after stopping the robot) when this process is gone")
    parser.add_argument("--verbose", "-v", action="store_true",
                        help="print a start line and the counters at exit on stderr")
    parser.add_argument("--backend", choices=BACKENDS, default=None,
                        help="emulated: the firmware model and the Wi-Fi emulation; arcos: a robot that "
                             "speaks ARCOS (default: arcos for a robot with an arcos: link in the "
                             "configuration, emulated otherwise)")
    parser.add_argument("--arcos", metavar="SPEC", default=None,
                        help="the robot's ARCOS link, tcp:HOST:PORT or serial:DEVICE[@BAUD] (9600 baud "
                             "by default); default: the robot's arcos: entry")
    parser.add_argument("--emulate-network", action="store_true",
                        help="with --backend arcos: apply the configuration's network block too "
                             "(off by default: the robot's link is real)")
    add_zenoh_args(parser, no_listen=True)
    return parser


def _id_list(text: str) -> tuple[int, ...]:
    try:
        return parse_id_list(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# --------------------------------------------------------------------------- stop conditions


def parent_watch(parent_pid: int | None) -> Callable[[], bool]:
    """A check that returns True once ``parent_pid`` has gone (always False for None).

    Polled by the loop every :data:`PARENT_POLL_S`. The agent does not use Linux's
    PR_SET_PDEATHSIG: it fires when the parent *thread* that spawned the agent ends, which would
    kill agents spawned from a worker thread of a live controller.
    """
    if parent_pid is None:
        return lambda: False
    was_child = os.getppid() == parent_pid

    def gone() -> bool:
        if was_child and os.getppid() != parent_pid:
            return True  # re-parented: our parent exited
        try:
            os.kill(parent_pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            return False  # exists, owned by someone else
        return False

    return gone


# --------------------------------------------------------------------------- the loop


class AgentLoop:
    """Serve one :class:`AgentCore` (a group of robots) over one Zenoh session.

    Use as a context manager: ``__enter__`` declares, per robot, the command subscriber, the
    state/link/truth publishers and the liveliness token, plus one e-stop subscriber and one
    liveliness subscriber on the controllers' tokens for all; ``__exit__`` undeclares them.
    :meth:`run` loops until ``stop`` is set. The group has one timer: the loop sleeps until the
    core's next event and wakes for a sample.
    """

    def __init__(self, session, fleet_id: str, core: AgentCore, clock: Clock | None = None) -> None:
        self.session = session
        self.fleet_id = fleet_id
        self.core = core
        self.clock = clock or WallClock()
        self.queue = SampleQueue(maxsize=1 << 16, clock=self.clock)
        self._robot_of_key = {wire.cmd_key(fleet_id, rid): rid for rid in core.robot_ids}
        self._publishers: dict[tuple[int, str], Any] = {}
        self._entities: list[Any] = []
        self.published = 0

    def __enter__(self) -> AgentLoop:
        s, f = self.session, self.fleet_id
        for rid in self.core.robot_ids:
            self._publishers[rid, wire.STATE] = declare_realtime_publisher(s, wire.state_key(f, rid))
            self._publishers[rid, wire.LINK] = declare_record_publisher(s, wire.link_key(f, rid))
            self._publishers[rid, wire.TRUTH] = s.declare_publisher(wire.truth_key(f, rid))
            self._entities.append(declare_queue_subscriber(s, wire.cmd_key(f, rid), self.queue.callback(TAG_CMD)))
        self._entities.extend(self._publishers.values())
        self._entities.append(declare_queue_subscriber(s, wire.estop_key(f), self.queue.callback(TAG_ESTOP)))
        self._entities.append(s.liveliness().declare_subscriber(
            wire.controller_key(f, "*"), self._controller_callback(), history=True))
        for rid in self.core.robot_ids:
            self._entities.append(s.liveliness().declare_token(wire.alive_key(f, rid)))
        return self

    def _controller_callback(self):
        """A liveliness callback on the controllers' tokens: stamps and enqueues, nothing else."""
        now, put, put_kind = self.clock.now, self.queue.put, zenoh.SampleKind.PUT

        def on_token(sample) -> None:
            put(Received(TAG_CTL_UP if sample.kind == put_kind else TAG_CTL_GONE, str(sample.key_expr), now(), b""))

        return on_token

    def __exit__(self, *exc: Any) -> None:
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        self._entities = []
        self._publishers = {}

    def handle(self, item: Received) -> None:
        """Feed one received sample to the core."""
        tag, core = item.tag, self.core
        if tag == TAG_CMD:
            rid = self._robot_of_key.get(item.key)
            if rid is not None:
                core.on_command(item.t, rid, item.payload)
        elif tag == TAG_ESTOP:
            core.on_estop(item.t)
        elif tag == TAG_CTL_GONE:
            core.on_controller_gone(item.t, wire.ctl_of_key(item.key))
        elif tag == TAG_CTL_UP:
            core.on_controller_alive(item.t, wire.ctl_of_key(item.key))

    def step(self, timeout: float) -> None:
        """Wait up to ``timeout`` [s] for samples, feed them to the core, advance and publish.

        The commands of one wait go to the core together, at the receive time of the last of
        them (a robot's second command of the wait starts a new group): a controller's tick
        arrives as one burst of a command per robot, and the core then draws all their
        downlinks at once instead of once per robot.
        """
        core = self.core
        robot_of_key = self._robot_of_key
        group: list[tuple[int, bytes, None]] = []
        in_group: set[int] = set()
        t_group = 0.0
        for item in self.clock.wait(self.queue, timeout):
            if item.tag == TAG_CMD:
                rid = robot_of_key.get(item.key)
                if rid is None:
                    continue
                if rid in in_group:
                    core.on_commands(t_group, group)
                    group, in_group = [], set()
                group.append((rid, item.payload, None))
                in_group.add(rid)
                t_group = item.t
            else:  # the e-stop, a controller's token: in arrival order after the commands before it
                if group:
                    core.on_commands(t_group, group)
                    group, in_group = [], set()
                self.handle(item)
        if group:
            core.on_commands(t_group, group)
        self.advance(self.clock.now())

    def advance(self, now: float) -> None:
        """Advance the core to ``now`` [s] and publish what is due, each on its robot's key."""
        publishers = self._publishers
        for rid, kind, payload, _ in self.core.advance(now):
            pub = publishers.get((rid, kind))
            if pub is not None:
                pub.put(payload)
                self.published += 1

    def time_to_next_event(self) -> float:
        return min(max(self.core.next_event_time() - self.clock.now(), 0.0), MAX_WAIT_S)

    def run(self, stop: StopFlag, parent_gone: Callable[[], bool] = lambda: False) -> None:
        """Loop until ``stop`` is set or the parent is gone, then stop every robot."""
        next_parent_check = self.clock.now()
        while not stop:
            self.step(self.time_to_next_event())
            now = self.clock.now()
            if now >= next_parent_check:
                next_parent_check = now + PARENT_POLL_S
                if parent_gone():
                    stop.set("parent gone")
        self.stop_robots()

    def stop_robots(self, linger_s: float = 0.5) -> None:
        """Hold every robot (as an e-stop does) and keep serving until each has reported it.

        Serving goes on until every robot has sent one more state report (at most one report
        period later) or ``linger_s`` [s] passed, so the last report on the wire says
        ``stopped``.
        """
        core = self.core
        now = self.clock.now()
        core.on_estop(now)
        sent = {rid: core.counters(rid)["reports_sent"] for rid in core.robot_ids}
        self.advance(now)
        deadline = now + linger_s
        while self.clock.now() < deadline:
            if all(core.counters(rid)["reports_sent"] > sent[rid] for rid in core.robot_ids):
                break
            self.step(min(self.time_to_next_event(), max(deadline - self.clock.now(), 0.0)))
        self.advance(self.clock.now())


# --------------------------------------------------------------------------- main


def main(argv: Sequence[str] | None = None) -> int:
    # SIGINT and SIGTERM set the flag: the loop then stops the robot, and the agent exits 0.
    def run(args: argparse.Namespace) -> int:
        with stop_on_signals(StopFlag()) as stop:
            return _serve(args, stop)

    return run_command(PROG, build_parser(), run, argv)


def _serve(args: argparse.Namespace, stop: StopFlag) -> int:
    parent_gone = parent_watch(args.parent_pid)
    clock = WallClock()
    ids = (args.id,) if args.id is not None else args.ids
    config = load_config(args.config)
    if _backend(args, config, ids) == "arcos":
        return _serve_arcos(args, stop, config, parent_gone)
    unknown = [rid for rid in ids if rid not in config.robot_ids]
    known = format_id_list(config.robot_ids)
    if unknown and args.ids is not None:
        raise ConfigError("--ids", f"no robots {format_id_list(unknown)} in the configuration (ids: {known})")
    if unknown:
        raise ConfigError("--id", f"no robot with this id in the configuration (ids: {known})", unknown[0])
    conf = zenoh_config_from_args(args, extra=config.zenoh)
    if not has_endpoints(conf):
        print(f"{PROG}: warning: no --listen/--connect endpoint and none in the configuration; "
              "this agent can reach nobody", file=sys.stderr)
    try:
        with zenoh.open(conf) as session:
            # The report cycle starts once the session is open: opening can take a while on a
            # loaded host, and a cycle started before it would publish its first reports late,
            # in one burst.
            core = build_core(config, ids, clock.now())
            with AgentLoop(session, config.fleet_id, core, clock) as loop:
                if args.verbose:
                    print(f"{PROG}: {_robots_text(ids)} of fleet {config.fleet_id!r} up "
                          f"(pid {os.getpid()})", file=sys.stderr, flush=True)
                keep_heap()
                with streaming_gc():
                    loop.run(stop, parent_gone)
    except zenoh.ZError as exc:
        raise RuntimeFault(f"Zenoh failed: {zenoh_error_text(exc)}") from None
    if args.verbose:
        for rid in ids:
            print(f"{PROG}: robot {rid} stopped ({stop.reason}); counters {core.counters(rid)}",
                  file=sys.stderr, flush=True)
    return 0


class ArcosAgentLoop(AgentLoop):
    """:class:`AgentLoop` serving an :class:`ArcosBridgeCore` over a connected robot link.

    Use as a context manager (the Zenoh entities of :class:`AgentLoop`, and the reader thread).
    """

    def __init__(self, session, fleet_id: str, core: ArcosBridgeCore, link: Link, spec: Any = "",
                 clock: Clock | None = None) -> None:
        super().__init__(session, fleet_id, core, clock)
        self.link = link
        self.spec = spec
        self.reader = LinkReader(link, self.queue, self.clock)

    def __enter__(self) -> ArcosAgentLoop:
        super().__enter__()
        self.reader.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.reader.stop()
        super().__exit__(*exc)

    def step(self, timeout: float) -> None:
        """Wait up to ``timeout`` [s] for robot bytes and samples, feed them to the core in
        arrival order, advance it, publish, and write to the robot what it wants sent."""
        core = self.core
        for item in self.clock.wait(self.queue, timeout):
            tag = item.tag
            if tag == TAG_ROBOT:
                core.feed(item.t, item.payload)
            elif tag == TAG_LINK_LOST:
                raise lost_link(self.spec, item.payload.decode(errors="replace"))
            else:
                self.handle(item)
        self.advance(self.clock.now())
        self.write()
        if core.fault is not None:
            raise RuntimeFault(f"robot {core.robot_id} ({self.spec}): {core.fault}")

    def write(self) -> None:
        """Write what the core wants sent to the robot."""
        write_output(self.link, self.core, self.spec)

    def stop_robots(self, linger_s: float = 0.5) -> None:
        """VEL 0 and RVEL 0; serve until one more SIP was reported or ``linger_s`` [s]; CLOSE."""
        core, clock = self.core, self.clock
        now = clock.now()
        core.hold(now)
        self.write()
        sent = core.counters()["reports_sent"]
        deadline = now + linger_s
        while clock.now() < deadline and core.counters()["reports_sent"] <= sent:
            self.step(min(self.time_to_next_event(), max(deadline - clock.now(), 0.0)))
        core.close(clock.now())
        self.write()
        self.advance(clock.now())


def _backend(args: argparse.Namespace, config: FleetConfig, ids: Sequence[int]) -> str:
    """``emulated`` or ``arcos``, from ``--backend``, ``--arcos`` and the robots' ``arcos:`` entries.

    Raises
    ------
    ConfigError
        ``--arcos`` or ``--emulate-network`` with the emulated backend; the arcos backend with
        ``--ids``; ``--ids`` naming a robot with an ``arcos:`` link and no ``--backend``.
    """
    linked = [rid for rid in ids if rid in config.robot_ids and config.robot(rid).arcos is not None]
    backend = args.backend
    if backend is None:
        if args.ids is not None:
            if linked:
                raise ConfigError("--ids", f"robots {format_id_list(linked)} have arcos: links; an ARCOS robot "
                                           "runs in an agent of its own (--id), or say --backend emulated")
            backend = "emulated"
        else:
            backend = "arcos" if linked or args.arcos is not None else "emulated"
    if backend == "emulated":
        if args.arcos is not None:
            raise ConfigError("--arcos", "only with --backend arcos", args.arcos)
        if args.emulate_network:
            raise ConfigError("--emulate-network", "only with --backend arcos (an emulated robot always "
                                                   "has the network block)")
    elif args.ids is not None:
        raise ConfigError("--ids", "--backend arcos drives one robot per process: use --id")
    return backend


def _serve_arcos(args: argparse.Namespace, stop: StopFlag, config: FleetConfig,
                 parent_gone: Callable[[], bool]) -> int:
    rid = args.id
    if rid not in config.robot_ids:
        raise ConfigError("--id", f"no robot with this id in the configuration (ids: "
                                  f"{format_id_list(config.robot_ids)})", rid)
    entry = config.robot(rid)
    if args.arcos is not None:
        spec = parse_link_spec(args.arcos, "--arcos")
    elif entry.arcos is not None:
        spec = parse_link_spec(entry.arcos, f"robots[{config.robot_ids.index(rid)}].arcos")
    else:
        raise ConfigError("--arcos", f"robot {rid} has no arcos: link in the configuration; give --arcos "
                                     "tcp:HOST:PORT or serial:DEVICE[@BAUD]")
    clock = WallClock()
    conf = zenoh_config_from_args(args, extra=config.zenoh)
    if not has_endpoints(conf):
        print(f"{PROG}: warning: no --listen/--connect endpoint and none in the configuration; "
              "this agent can reach nobody", file=sys.stderr)
    core = build_bridge(config, rid, clock.now(), emulate_network=args.emulate_network or None)
    try:
        with open_link(spec) as link, zenoh.open(conf) as session:
            if not connect_robot(core, link, clock, stop, spec):
                _leave(core, link, clock, spec)
                return 0
            try:
                with ArcosAgentLoop(session, config.fleet_id, core, link, spec, clock) as loop:
                    if args.verbose:
                        name, cls, sub = core.client.robot_id_strings or ("?", "?", "?")
                        print(f"{PROG}: robot {rid} of fleet {config.fleet_id!r} up (pid {os.getpid()}): "
                              f"ARCOS robot {name!r} ({cls}/{sub}) on {spec}", file=sys.stderr, flush=True)
                    keep_heap()  # as the emulating agent: no memory-map calls to wait in while it runs a robot
                    loop.run(stop, parent_gone)
            except BaseException:  # a fault (a silent robot may still listen), Zenoh, a bug: stop it if it can
                _leave(core, link, clock, spec)
                raise
    except zenoh.ZError as exc:
        raise RuntimeFault(f"Zenoh failed: {zenoh_error_text(exc)}") from None
    if args.verbose:
        print(f"{PROG}: robot {rid} stopped ({stop.reason}); counters {core.counters()}", file=sys.stderr, flush=True)
    return 0


def _leave(core: ArcosBridgeCore, link: Link, clock, spec) -> None:
    """Best effort on the way out of a fault: VEL 0, RVEL 0 and CLOSE, if the link still takes them."""
    try:
        core.hold(clock.now())
        core.close(clock.now())
        write_output(link, core, spec)
    except (RuntimeFault, OSError, ValueError):
        pass


def _robots_text(ids: Sequence[int]) -> str:
    return f"robot {ids[0]}" if len(ids) == 1 else f"robots {format_id_list(ids)}"


if __name__ == "__main__":
    sys.exit(main())
