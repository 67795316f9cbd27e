"""The real-time run (``fleet-controller``): the control loop on the wall clock and Zenoh.

:class:`RealtimeRun` builds what a run needs, in order, before anything moves, then hands over
to :class:`fleet.run.loop.ControlLoop` -- the loop a virtual-time run executes too:

1. the MCAP log (:class:`fleet.log.runlog.McapRunLog`, beside the live summary digest);
2. the Zenoh session, the claim of the fleet (:class:`fleet.run.claim.ControlClaim`: another
   controller driving it, or claiming it with a smaller id, is exit 3 with one line naming it;
   the winner holds ``fleet/{fleet}/controller/{ctl}`` and stamps ``ctl`` on its commands), and
   the controller's entities on the session (:class:`FleetSession`): subscribers
   on every robot's state, link and truth keys and on the agents' liveliness tokens, whose
   callbacks only stamp and enqueue; one real-time publisher per robot and one for the e-stop;
3. the ``robot-agent`` processes (:class:`fleet.run.agents.AgentProcesses`), unless told not to.

The loop then waits for the fleet, ticks, stops every robot (:mod:`fleet.run.protocol`). At the
end the spawned agents are terminated while samples are still recorded, the controller's
counters are the log's last record, and the summary (computed by the digest from exactly what
the log holds, as ``fleet-log summary`` computes it from the file) is attached to the log and
written beside it.

Faults: an agent lost or a robot not following under ``runtime.on_agent_loss: stop``, another
controller on the fleet (:mod:`fleet.run.claim`), a fleet that never comes up, Zenoh failing, a
log that cannot be written, or an internal error all end in the robots stopped, the log finished
and exit 3; a signal (SIGINT, SIGTERM, SIGHUP) is a normal early stop, and so is
the first breach under ``runtime.on_breach: stop`` (this command's default; exit 0). Times are
wall-clock seconds (``time.time()``), the clock the agents stamp with.

**A log that cannot be written** (ENOSPC, EIO, EFBIG, a closed file, a writer too far behind):
every write is checked (:class:`fleet.log.runlog.McapRunLog`), the loop notices the fault right
after the tick or wait in which it happened and stops and e-stops every robot; the log ends at
its last whole chunk, and is finished (summary section, footer, the summary attached) as far as
the disk allows. The summary (with ``log_fault`` and the commands published but not in the
log) goes to stdout and beside the log if it fits there, and the one-line error names the fault
and the run time it was noticed at.
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import zenoh
from rich.console import Console
from rich.live import Live
from rich.text import Text

from fleet.config import FleetConfig
from fleet.errors import ConfigError, FleetError, RuntimeFault
from fleet.idlist import format_id_list
from fleet.log.digest import RunDigest
from fleet.log.layout import SUMMARY_ATTACHMENT, summary_path_for
from fleet.log.mcapwrite import LogWriteError
from fleet.log.recorder import McapRecorder
from fleet.log.runlog import LOG_FAULT, McapRunLog, Tee, describe_log_error
from fleet.net import wire
from fleet.net.samples import (
    STOP_SIGNALS,
    Clock,
    Received,
    StopFlag,
    WallClock,
    keep_heap,
    loop_switch_interval,
    streaming_gc,
)
from fleet.net.transport import ChannelQueue, declare_realtime_publisher, zenoh_error_text
from fleet.run.agents import AGENT_GRACE_S, AgentProcesses
from fleet.run.claim import ControlClaim
from fleet.run.core import ControllerCore
from fleet.run.live import LiveOptions, LiveView, open_live
from fleet.run.loop import TAG_ALIVE, TAG_GONE, ControlLoop, LoopOutcome, LoopSettings, TickRecord
from fleet.run.protocol import START_PHASE, Fault, overload_fault, tick_count

__all__ = [
    "MODE", "STOP_SIGNALS", "FLUSH_PERIOD_S", "RunOptions", "RunResult", "StopRequest", "FleetSession",
    "ZenohTransport", "RealtimeRun", "agent_endpoint", "set_niceness",
]

MODE = "realtime"
#: The controller's stop flag (set by SIGINT, SIGTERM, SIGHUP or code).
StopRequest = StopFlag
#: Live status refresh period [s].
STATUS_PERIOD_S = 0.5
#: ``runtime.on_breach`` when the configuration leaves it unset: a real fleet stops at the first
#: breach (its law is undefined past its barrier).
DEFAULT_ON_BREACH = "stop"
#: The log's open chunk is written right after a tick, at the last tick before this much time
#: has passed since the previous write [s], so compression never runs just before a tick and a
#: SIGKILL loses at most this much of the log.
FLUSH_PERIOD_S = 1.0


# --------------------------------------------------------------------------- endpoints


def agent_endpoint(listen_endpoint: str) -> str:
    """The endpoint a local agent connects to for a listen endpoint (any-address -> loopback).

    Raises
    ------
    ConfigError
        Port 0 (the real port is not known before the session starts).
    """
    locator = listen_endpoint.split("#", 1)[0].split("?", 1)[0]
    proto, _, address = locator.partition("/")
    host, _, port = address.rpartition(":")
    if port in ("", "0"):
        raise ConfigError("--listen", "spawned agents need a fixed port to connect to", listen_endpoint)
    host = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]", "": "127.0.0.1"}.get(host, host)
    return f"{proto}/{host}:{port}"


# --------------------------------------------------------------------------- scheduling


def set_niceness(target: int | None) -> tuple[int, str | None]:
    """Run this process (and the agents it will spawn: children inherit it) at niceness
    ``target`` (``runtime.nice``; None: leave it). Returns the niceness it runs at and, when the
    change was refused (lowering it needs root or CAP_SYS_NICE), one line saying so; the run goes
    on either way."""
    current = os.getpriority(os.PRIO_PROCESS, 0)
    if target is None or target == current:
        return current, None
    try:
        os.setpriority(os.PRIO_PROCESS, 0, target)
    except OSError as exc:  # PermissionError without the privilege
        return current, (f"runtime.nice = {target} not applied ({exc.strerror or exc}; lowering it needs root or "
                         f"CAP_SYS_NICE): running at nice {current}")
    return os.getpriority(os.PRIO_PROCESS, 0), None


# --------------------------------------------------------------------------- Zenoh


class FleetSession:
    """The controller's Zenoh entities on one session (a context manager).

    Subscribers (state, link, truth of every robot, by wildcard: FIFO channels that ``samples``,
    a :class:`fleet.net.transport.ChannelQueue`, drains) and a liveliness subscriber with history
    on the agents' tokens (a callback that only stamps and enqueues) all feed ``samples``.
    One real-time command publisher per robot and one for the e-stop.

    Every robot's state, link and truth key is also declared as a key expression on the
    session: Zenoh then routes an incoming sample by the declared resource instead of matching
    its key against every subscription, which at 1,000 robots (30,000 samples a second on 3,000
    distinct keys) took Zenoh's receive threads from about 1.9 cores to 0.07 (measured on this
    2-core machine).
    """

    def __init__(self, session, fleet_id: str, robot_ids: Sequence[int], samples: ChannelQueue,
                 clock: Clock) -> None:
        self.session = session
        self.fleet_id = fleet_id
        self.robot_ids = tuple(robot_ids)
        self.samples = samples
        self.clock = clock
        self.publishers: dict[int, Any] = {}
        self.estop_publisher: Any = None
        self._entities: list[Any] = []
        self._keyexprs: list[Any] = []

    def _alive_callback(self):
        now = self.clock.now
        put = self.samples.put
        put_kind = zenoh.SampleKind.PUT

        def on_alive(sample) -> None:
            tag = TAG_ALIVE if sample.kind == put_kind else TAG_GONE
            put(Received(tag, str(sample.key_expr), now(), b""))

        return on_alive

    def __enter__(self) -> FleetSession:
        s, f, q = self.session, self.fleet_id, self.samples
        for leaf in (wire.STATE, wire.LINK, wire.TRUTH):
            self._keyexprs.extend(s.declare_keyexpr(wire.robot_key(f, rid, leaf)) for rid in self.robot_ids)
            self._entities.append(q.subscribe(s, wire.robot_key(f, "*", leaf), leaf))
        for rid in self.robot_ids:
            self.publishers[rid] = declare_realtime_publisher(s, wire.cmd_key(f, rid))
        self.estop_publisher = declare_realtime_publisher(s, wire.estop_key(f))
        self._entities.extend(self.publishers.values())
        self._entities.append(self.estop_publisher)
        self._entities.append(s.liveliness().declare_subscriber(
            wire.alive_key(f, "*"), self._alive_callback(), history=True))
        return self

    def __exit__(self, *exc: Any) -> None:
        self.samples.clear()
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        for ke in self._keyexprs:
            try:
                self.session.undeclare(ke)
            except zenoh.ZError:
                pass
        self._entities = []
        self._keyexprs = []


class ZenohTransport:
    """The loop's transport over a :class:`FleetSession`."""

    def __init__(self, fs: FleetSession) -> None:
        self.samples = fs.samples
        self._publishers = fs.publishers
        self._estop = fs.estop_publisher

    def put_commands(self, commands, sent: list, now) -> None:
        publishers, record = self._publishers, sent.append
        for robot_id, payload, command in commands:
            sent_at = now()
            publishers[robot_id].put(payload)
            record((robot_id, payload, sent_at, command))

    def put_estop(self, payload: bytes) -> None:
        self._estop.put(payload)

    def end_burst(self) -> None:
        os.sched_yield()  # let Zenoh's I/O threads (and, on a busy host, the agents) send first


# --------------------------------------------------------------------------- status line


class StatusLine:
    """A one-line live status on stderr (rich), refreshed after a tick at most every 0.5 s."""

    def __init__(self, enabled: bool) -> None:
        self.live = None
        self._next = 0.0
        self.worst = float("inf")
        if enabled:
            console = Console(stderr=True, highlight=False)
            self.live = Live(console=console, auto_refresh=False, transient=False,
                             redirect_stdout=False, redirect_stderr=False)
            self.live.start()

    def observer(self, duration_s: float, loop: ControlLoop) -> Callable[[TickRecord], None]:
        """A tick observer that keeps the worst margin and shows the status."""
        lateness = [0.0]

        def observe(record: TickRecord) -> None:
            margin = record.worst_margin
            if margin == margin:
                self.worst = min(self.worst, margin)
            lateness[0] = max(lateness[0], record.lateness_s)
            if self.live is None or record.t < self._next:
                return
            self._next = record.t + STATUS_PERIOD_S
            links = loop.core.links
            astray = loop.monitor.not_following
            robots = " ".join(f"{rid}:{links[rid].states_received}/{links[rid].states_rejected}"
                              + ("!LOST" if rid in record.lost else "!NOT-FOLLOWING" if rid in astray else "")
                              for rid in loop.ids)
            line = (f"{record.t_run:5.1f}/{duration_s:g}s  margin {margin:+.2f} (min {self.worst:+.2f})  "
                    f"late max {lateness[0] * 1e3:.1f}ms missed {record.missed}  states rx/rej {robots}")
            self.live.update(Text(line, no_wrap=True, overflow="ellipsis"), refresh=True)

        return observe

    def close(self) -> None:
        if self.live is not None:
            self.live.stop()
            self.live = None


# --------------------------------------------------------------------------- the run


@dataclass(frozen=True)
class RunOptions:
    """How to run, beyond the configuration.

    duration_s : run length [s] (ticks: round(duration_s * rate_hz)).
    log_path : the MCAP file.
    zenoh_conf : the session's configuration (endpoints already set).
    agent_connect : endpoint spawned agents connect to (None with spawn=False).
    agent_zenoh_config : Zenoh JSON5 file the spawned agents read (``{id}``: each agent's robot
        id); None: none.
    agent_zenoh_mode : the spawned agents' session mode (None: their configuration's).
    spawn : start robot-agent processes (one per robot, or per robots_per_agent robots).
    law : law name (None: the configuration's).
    status : show the live status line (only if stderr is a terminal).
    verbose : start and end lines on stderr.
    live : the Foxglove live view's address and rate (:mod:`fleet.run.live`); None: off.
    """

    duration_s: float
    log_path: Path
    zenoh_conf: Any
    agent_connect: str | None = None
    spawn: bool = True
    law: str | None = None
    status: bool = True
    verbose: bool = True
    listen: tuple[str, ...] = ()
    robots_per_agent: int = 1
    live: LiveOptions | None = None
    agent_zenoh_config: str | None = None
    agent_zenoh_mode: str | None = None


@dataclass
class RunResult:
    """Outcome: exit code (0, 3), reason (``completed``, a signal name, ``breach``, ``agent_lost``,
    ``not_following``, ``controller`` (another controller has the fleet), ``fault``, ``startup``,
    ``log``, ``log_fault``, ``zenoh``), one line for stderr, the summary (None if no run) and
    paths."""

    exit_code: int
    reason: str
    message: str = ""
    summary: dict | None = None
    log_path: Path | None = None
    summary_path: Path | None = None
    details: dict = field(default_factory=dict)


class RealtimeRun:
    """One real-time run (see the module docstring). ``RealtimeRun(...).run() -> RunResult``.

    ``open_session`` (default ``zenoh.open``) and ``agent_processes`` (default
    :class:`~fleet.run.agents.AgentProcesses`) build the session and the agents; with the
    ``clock`` they are what a test swaps to run this exact code path in virtual time.
    """

    def __init__(self, config: FleetConfig, options: RunOptions, stop: StopRequest | None = None,
                 clock: Clock | None = None, err: TextIO | None = None,
                 open_session: Callable[[Any], Any] = zenoh.open,
                 agent_processes: Callable[..., Any] = AgentProcesses) -> None:
        self.config = config
        self.options = options
        self.stop = stop if stop is not None else StopRequest()
        self.clock = clock or WallClock()
        self.err = err or sys.stderr
        self.law_name = options.law or config.controller.law
        self.open_session = open_session
        self.agent_processes = agent_processes
        self.status = StatusLine(False)
        self.loop: ControlLoop | None = None
        self.agents: Any = None
        self.log: McapRunLog | None = None
        self.digest = RunDigest(config.fleet_id, config.control, self.law_name, config.runtime.max_state_age_s)
        self.live: LiveView | None = None

    def say(self, text: str) -> None:
        if self.options.verbose:
            if self.status.live is not None:
                self.status.live.console.print(f"fleet-controller: {text}", markup=False)
            else:
                print(f"fleet-controller: {text}", file=self.err, flush=True)

    # ------------------------------------------------------------------ top level

    def run(self) -> RunResult:
        """Start the live view (``options.live``), then :meth:`run_logged`; the view stops at the end."""
        try:
            self.live = open_live(self.config, self.options.live, self.clock.now)
        except RuntimeFault as exc:  # e.g. its port is taken: exit 3 before any robot moves
            return RunResult(3, "live", str(exc))
        if self.live is not None:
            self.say(f"live view on {self.live.url} (Foxglove: Open connection, Foxglove WebSocket)")
        try:
            return self.run_logged()
        finally:
            if self.live is not None:
                self.live.close()
                self.say(self.live.report())

    def run_logged(self) -> RunResult:
        """Open the log, run, stop, summarise. Never raises for runtime faults (exit 3)."""
        opts = self.options
        recorder = McapRecorder(opts.log_path, metadata=self._metadata(), config_text=self.config.source_text,
                                flush_interval_s=None)  # flushed by the loop, between ticks
        try:
            recorder.open()
        except RuntimeFault as exc:
            return RunResult(3, "log", str(exc))
        try:
            self.log = McapRunLog(recorder, self.config.fleet_id, self.config.robot_ids,
                                  flush_period_s=max(FLUSH_PERIOD_S - 1.0 / self.config.rate_hz, 0.0))
            result = self._guarded_session()
            result.log_path = opts.log_path
            if self.digest.started:
                self._attach_summary(recorder, result)
        finally:
            self.status.close()
            try:
                recorder.close()
            except LogWriteError as exc:  # the last chunk or the footer did not fit, or an earlier fault
                if self.log is not None and self.log.fault is None:
                    self.log.fault = exc
        if self.log is not None and self.log.fault is not None:
            self._log_fault_result(recorder, result)
        return self._write_summary(result)

    def _metadata(self) -> dict[str, Any]:
        c = self.config
        return {"mode": MODE, "law": self.law_name, "config_name": c.name, "fleet_id": c.fleet_id,
                "rate_hz": c.rate_hz, "duration_s": self.options.duration_s,
                "robots": list(c.robot_ids), "config_path": c.source_path,
                "spawn": self.options.spawn, "pid": os.getpid(), "nice": os.getpriority(os.PRIO_PROCESS, 0)}

    def _guarded_session(self) -> RunResult:
        """The session and the loop; every runtime fault becomes an exit-3 result."""
        try:
            return self._run_session()
        except zenoh.ZError as exc:
            return self._fault_result("zenoh", f"Zenoh failed: {zenoh_error_text(exc)}")
        except FleetError as exc:
            return self._fault_result("fault", str(exc))
        except Exception as exc:  # a bug: the robots are stopped, the log finished, exit 3
            return self._fault_result("fault", f"internal error: {type(exc).__name__}: {exc}",
                                      trace=traceback.format_exc())

    def _sink(self) -> Tee:
        return Tee(self.log, self.digest, *((self.live,) if self.live is not None else ()))

    def _fault_result(self, reason: str, message: str, trace: str | None = None) -> RunResult:
        t = self.clock.now()
        loop = self.loop
        try:
            sink = loop.sink if loop is not None else self._sink()
            sink.event(t, "fault", reason=reason, message=message, **({"traceback": trace} if trace else {}))
            if loop is not None and loop.t0 is not None and loop.t_end is None:
                loop.t_end = t
                loop.stop_event(t, "fault", 3)
        except Exception:
            pass
        return RunResult(3, reason, message)

    def _run_session(self) -> RunResult:
        opts, config = self.options, self.config
        samples = ChannelQueue(self.clock)
        with (self.open_session(opts.zenoh_conf) as session,
              ControlClaim(session, config.fleet_id, self.clock, config.runtime.claim_window_s) as claim):
            refusal = claim.acquire()  # before any agent is spawned or any command sent
            if refusal is not None:
                return self._fault_result("controller", refusal)
            with FleetSession(session, config.fleet_id, config.robot_ids, samples, self.clock) as fs:
                self.loop = self._build_loop(ZenohTransport(fs), claim.ctl)
                if opts.spawn:
                    self.agents = self.agent_processes(config.source_path, config.robot_ids, opts.agent_connect or "",
                                                       robots_per_agent=opts.robots_per_agent,
                                                       zenoh_config=opts.agent_zenoh_config,
                                                       zenoh_mode=opts.agent_zenoh_mode)
                try:
                    keep_heap()
                    with streaming_gc(), loop_switch_interval():
                        return self._drive()
                finally:
                    self._shutdown()

    def _build_loop(self, transport: ZenohTransport, ctl: str | None) -> ControlLoop:
        config, opts = self.config, self.options
        runtime = config.runtime
        settings = LoopSettings(
            rate_hz=config.rate_hz, n_ticks=tick_count(opts.duration_s, config.rate_hz),
            startup_timeout_s=runtime.startup_timeout_s, start_delay_s=START_PHASE / config.rate_hz,
            on_agent_loss=runtime.on_agent_loss, max_state_age_s=runtime.max_state_age_s,
            on_breach=runtime.breach_policy(DEFAULT_ON_BREACH), stop_timeout_s=runtime.stop_timeout_s)
        loop = ControlLoop(ControllerCore(config.control, self.law_name, ctl), settings, transport, self.clock,
                           self._sink(), [list(e) for e in config.formation.edges_ids], stop=self.stop,
                           startup_check=self._agents_exited, say=self.say,
                           fault_check=self._fault_check(transport.samples))
        return loop

    def _fault_check(self, samples: ChannelQueue):
        """The loop's fault check: the log's write errors, and while the run is running, a
        controller that cannot keep up with its samples (:func:`~fleet.run.protocol.overload_fault`)."""
        log, clock, limit, n = self.log, self.clock, self.config.runtime.max_state_age_s, self.config.n

        def check() -> Fault | None:
            fault = log.check() if log is not None else None
            loop = self.loop
            if fault is None and loop is not None and loop.phase == "running":
                now = clock.now()  # behind since before the start (the agents' first reports) counts from t0
                fault = overload_fault(min(samples.backlog_s(now), now - loop.t0), limit, n, samples.stalled_s(now))
            return fault

        return check

    def _agents_exited(self) -> str | None:
        if self.agents is None:
            return None
        gone = self.agents.exited()
        if not gone:
            return None
        text = ", ".join(f"robot {rid} exited with code {code}" for rid, code in sorted(gone.items()))
        return f"agent did not come up: {text}"

    def _drive(self) -> RunResult:
        """Spawn the agents, wait for the fleet, run and stop it."""
        loop, config, opts = self.loop, self.config, self.options
        if self.agents is not None:
            pids = self.agents.start()
            loop.sink.event(self.clock.now(), "agents_spawned", pids={str(k): v for k, v in pids.items()},
                            connect=opts.agent_connect)
        where = ", ".join(opts.listen) or "the configured endpoints"
        self.say(f"{config.name}: waiting for robots {format_id_list(config.robot_ids)} (listening on {where})")
        failure = loop.wait_for_fleet()
        if failure is not None:
            return self._result(failure, "before the run started")
        self.status = StatusLine(opts.status and self.err.isatty())
        loop.observers.append(self.status.observer(opts.duration_s, loop))
        self.say(f"{config.name}: all robots up, running {opts.duration_s:g} s at {config.rate_hz:g} Hz "
                 f"({self.law_name}); log {opts.log_path}")
        loop.run_ticks()
        loop.stop_robots()
        return self._result(loop.outcome())

    def _result(self, outcome: LoopOutcome, when: str = "") -> RunResult:
        if outcome.fault is not None:
            return RunResult(3, outcome.fault.reason, outcome.fault.message)
        if outcome.reason == "completed":
            return RunResult(0, "completed")
        if outcome.reason == "breach":
            policy = self.loop.policy
            return RunResult(0, "breach", f"the first breach at tick {policy.first_tick}: every robot stopped "
                                          f"(runtime.on_breach: {policy.policy})")
        return RunResult(0, outcome.reason, f"interrupted by {outcome.reason}" + (f" {when}" if when else ""))

    def _shutdown(self) -> None:
        """Always runs: stop commands if not sent yet, agents terminated while still recording,
        then the counters event (nothing is published after it)."""
        loop = self.loop
        if loop is None:
            return
        loop.phase = "stopping"
        if not loop.stop_sent and loop.t0 is not None:
            try:  # robots moved: stop them
                loop.send_stop(self.clock.now())
            except Exception:
                pass
            loop.stop_sent = True
        if self.agents is not None:
            codes = self.agents.terminate(AGENT_GRACE_S, wait=self._pump_quietly)
            self._pump_quietly(0.0)
            try:
                loop.sink.event(self.clock.now(), "agents_exited", codes={str(k): v for k, v in codes.items()})
            except Exception:
                pass
        try:
            loop.sink.event(self.clock.now(), "counters", **loop.counters(self.log.unrecorded),
                            log_backlog_max_bytes=self.log.recorder.backlog_max_bytes)
        except Exception:
            pass

    def _pump_quietly(self, timeout: float) -> None:
        try:
            self.loop.pump(timeout)
        except Exception:
            time.sleep(timeout)

    # ------------------------------------------------------------------ summary

    def _attach_summary(self, recorder: McapRecorder, result: RunResult) -> None:
        """The summary of what the log holds (the digest), attached to the log (after a log
        fault: with ``log_fault``, if the disk still takes it)."""
        try:
            summary = self.digest.summary(self.config.name, MODE)
        except (ValueError, FleetError) as exc:
            result.details["summary_error"] = str(exc)
            if result.exit_code == 0 and self.digest.started:  # a run with no summary is a fault, never a quiet end
                result.exit_code, result.reason = 3, "fault"
                result.message = f"the run has no summary: {exc}"
            return
        result.summary = summary
        if self.log.fault is not None:
            summary.update(self._log_fault_fields(recorder, closed=False))
        try:
            recorder.add_attachment(SUMMARY_ATTACHMENT, json.dumps(summary, indent=2).encode(), "application/json",
                                    salvage=True)
        except LogWriteError as exc:
            self.log.fault = self.log.fault or exc

    def _log_fault_fields(self, recorder: McapRecorder, closed: bool = True) -> dict[str, Any]:
        """The summary's account of a log fault: ``log_fault`` (the error, when it was noticed,
        what the file lost and, once it is ``closed``, whether it was finished and holds the
        summary) and the commands the file holds."""
        log, loop = self.log, self.loop
        exc = log.fault
        t = loop.fault_t if loop is not None else None
        t0 = loop.t0 if loop is not None else None
        published = sum(loop.published.values()) if loop is not None else None
        logged = log.commands_on_disk()
        return {
            "log_fault": {
                "error": exc.code, "message": exc.reason, "t": t,
                "t_run": (t - t0) if t is not None and t0 is not None else None,
                "messages_not_logged": recorder.messages - recorder.messages_on_disk + log.dropped,
                **({"log_finished": recorder.footer_written,
                    "summary_in_log": SUMMARY_ATTACHMENT in recorder.attachments_on_disk} if closed else {}),
            },
            "commands_published": published,
            "commands_logged": logged,
            "commands_unlogged": None if published is None else published - logged,
        }

    def _log_fault_result(self, recorder: McapRecorder, result: RunResult) -> None:
        """Exit 3 with one line naming the fault and when it was noticed; the summary's account."""
        loop = self.loop
        fields = self._log_fault_fields(recorder)
        if result.summary is not None:
            result.summary.update(fields)
        fault = fields["log_fault"]
        if fault["t_run"] is not None:
            when = f"at {fault['t_run']:.1f} s of the run"
        elif loop is None or loop.t0 is None:
            when = "before the run started (no robot moved)"
        else:
            when = "while it was being finished, after the run"
        published, unlogged = fields["commands_published"], fields["commands_unlogged"]
        lost = f"; {unlogged} of {published} commands published are not in the log" if published else ""
        stopped = "; every robot stopped" if loop is not None and loop.t0 is not None else ""
        line = f"{describe_log_error(self.log.fault, self.options.log_path)} {when}{stopped}{lost}"
        if result.exit_code == 3 and result.reason != LOG_FAULT and result.message:  # another fault came first
            result.message = f"{result.message}; and {line}"
            return
        result.exit_code, result.reason = 3, LOG_FAULT
        result.message = line

    def _write_summary(self, result: RunResult) -> RunResult:
        if result.summary is None:
            return result
        path = summary_path_for(self.options.log_path)
        try:
            path.write_text(json.dumps(result.summary, indent=2) + "\n")
            result.summary_path = path
        except OSError as exc:
            try:
                path.unlink()  # no half a summary beside the log
            except OSError:
                pass
            if result.reason == LOG_FAULT:
                result.message += f"; the summary is only on stdout ({path}: {exc.strerror or exc})"
            else:
                result.exit_code, result.reason = 3, "log"
                result.message = f"cannot write {path}: {exc.strerror or exc}"
        return result
