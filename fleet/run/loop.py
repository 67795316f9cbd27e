"""The control loop, once: the code every sampled run executes, in real time or virtual time.

:class:`ControlLoop` runs the protocol of :mod:`fleet.run.protocol` on a
:class:`~fleet.run.core.ControllerCore`. What differs between a real-time run and a virtual one
is injected, never branched on:

- the **clock** (:class:`fleet.net.samples.Clock`): ``now``, ``sleep_until`` and ``wait`` for
  samples -- the wall clock and a blocking queue in real time, a clock whose waits advance the
  simulated agents in virtual time (:class:`fleet.run.virtual.VirtualClock`);
- the **transport** (:class:`Transport`): where commands and e-stops go and where received
  samples (states, link batches, truth, liveliness changes) arrive -- Zenoh publishers and
  subscriber callbacks, or the in-memory agents of a virtual run;
- the **sink** (:class:`RunSink`): what is recorded -- the MCAP log, the live summary digest, or
  both.

Phases: start-up (wait until every robot is alive and has reported, or give up after
``startup_timeout_s``), running (ticks on the absolute schedule; between ticks, samples are
handled as they arrive, in batches), stopping (stop event, e-stop on a fault, stop rounds,
the wait for every robot to confirm it stopped, linger). The shell that owns the loop may then
:meth:`ControlLoop.pump` while it shuts down agents, and write :meth:`ControlLoop.counters` as
the log's last record.

Policies, applied here once for real and virtual time: ``runtime.on_agent_loss``
(:class:`~fleet.run.protocol.FleetMonitor`), ``runtime.on_breach``
(:class:`~fleet.run.protocol.BreachPolicy`: ``stop`` ends the run at the first breach as
``breach``, ``hold`` zeroes the commands of the robots it holds), and faults the shell reports
while the loop runs (``fault_check``: a log that cannot be written), which stop and e-stop every
robot at once.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol

import msgpack
import numpy as np

from fleet.control.formation import ControlOutput, FormationController
from fleet.errors import FleetError
from fleet.idlist import format_id_list
from fleet.net import wire
from fleet.net.samples import Clock, Received, SampleQueue, StopFlag, received_many_of
from fleet.run.core import ControllerCore
from fleet.run.protocol import (
    DEFAULT_STOP_TIMEOUT_S,
    LINGER_S,
    START_BACKLOG_PERIODS,
    STOP_ROUNDS,
    BreachPolicy,
    BreachTracker,
    Event,
    Fault,
    FleetMonitor,
    LoopHealth,
    StopConfirmation,
    TickSchedule,
    breach_flags,
    diagnostics_record,
    not_following,
    startup_backlog_problem,
)

__all__ = ["TAG_ALIVE", "TAG_GONE", "MAX_WAIT_S", "MAX_REJECT_EVENTS", "Transport", "RunSink", "LoopSettings",
           "TickRecord", "LoopOutcome", "ControlLoop", "robot_of"]

TAG_ALIVE = "alive"
TAG_GONE = "gone"
#: Longest single wait for samples while not ticking [s] (bounds how late a stop request is seen).
MAX_WAIT_S = 0.1
#: Rejected state payloads logged one by one (``state_rejected`` events, with the reason) per
#: run; every reject is counted (``counters`` event, summary), the first ones also explained.
MAX_REJECT_EVENTS = 1000


class Transport(Protocol):
    """Where the loop's commands go and its samples come from."""

    samples: SampleQueue

    def put_commands(self, commands: list[tuple[int, bytes, wire.Command]], sent: list, now: Callable[[], float]
                     ) -> None:
        """Send each encoded command ``(robot_id, payload, command)`` (``command``: the same,
        decoded) to its robot, in order, appending ``(robot_id, payload, sent_at, command)`` to
        ``sent`` as each goes (``sent_at = now()`` just before it: a put that raises leaves the
        commands sent before it recorded)."""
        ...

    def put_estop(self, payload: bytes) -> None:
        """Send the fleet's e-stop."""
        ...

    def end_burst(self) -> None:
        """Every command of a tick has been put (a real transport may yield to its I/O threads)."""
        ...


class RunSink(Protocol):
    """What the loop records (the MCAP log, the live summary digest, or both)."""

    def commands(self, stamp: float, sent: list[tuple[int, bytes, float, wire.Command]]) -> None:
        """A tick's (or a stop round's) commands as sent: ``(robot_id, payload, sent_at, command)``,
        every one stamped ``stamp`` [s]."""
        ...
    def received(self, item: Received) -> None: ...
    def received_many(self, items: list[Received]) -> None:
        """:meth:`received` of each, in order (optional: the loop calls ``received`` of each
        sample of a sink without it, :func:`fleet.net.samples.received_many_of`)."""
        ...
    def estop(self, payload: bytes, t: float) -> None: ...
    def tick(self, record: TickRecord) -> None: ...
    def event(self, t: float, name: str, **fields: Any) -> None: ...
    def flush_point(self) -> None:
        """The loop has time now (right after a tick, or while idle): a log may write its chunk."""
        ...


@dataclass(frozen=True)
class LoopSettings:
    """How the loop runs: rate [Hz], ticks, start-up timeout [s], the controller's start delay
    after the fleet is ready [s] (the start rule, :func:`fleet.run.protocol.schedule_start`),
    the agent-loss policy, the stale-state threshold [s], the breach policy
    (:class:`~fleet.run.protocol.BreachPolicy`; ``continue`` unless a runner says otherwise), the
    longest wait for the robots to confirm their stop at the end [s], and the policy for a robot
    that does not follow (None: the agent-loss policy; a virtual run, which measures, says
    ``record``: :class:`fleet.run.protocol.FleetMonitor`)."""

    rate_hz: float
    n_ticks: int
    startup_timeout_s: float
    start_delay_s: float
    on_agent_loss: str = "stop"
    max_state_age_s: float = 1.0
    on_breach: str = "continue"
    stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_S
    on_not_following: str | None = None

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def duration_s(self) -> float:
        return self.n_ticks / self.rate_hz


#: The decoders of the samples the loop decodes once for every consumer
#: (:meth:`ControlLoop._handle_data`); a link batch stays a payload (its consumers read its events
#: as rows, :func:`fleet.net.wire.link_event_rows`).
_DECODERS = {wire.STATE: wire.decode_state, wire.TRUTH: wire.decode_truth}
#: The agents' data samples, handled in runs (:meth:`ControlLoop.handle_all`).
_DATA_TAGS = frozenset((wire.STATE, wire.TRUTH, wire.LINK, wire.TRUTHS, wire.STATES))


@dataclass(frozen=True)
class TickRecord:
    """One tick, as the loop saw it: inputs of :func:`fleet.run.protocol.diagnostics_record`.

    t : tick start on the loop's clock [s]; t_run : t - t0 [s]; k : schedule index;
    lateness_s, compute_s [s]; missed : ticks skipped so far; out : the control output;
    controller : the law and its bounds; margins, breaches (per edge, per robot);
    state_ages (n,) [s]; cmd_lag (n,) commands sent but not yet in the robot's ``cmd_seq``;
    stale (n,) bool; lost : robot ids; stale_edges (l,) bool; not_following (n,) bool (stale,
    or reporting another controller); foreign_ctl : robot id -> the other controller its newest
    state reports.
    """

    t: float
    t_run: float
    k: int
    lateness_s: float
    compute_s: float
    missed: int
    out: ControlOutput
    controller: FormationController
    edge_margin: np.ndarray
    angle_margin: np.ndarray
    edge_breach: np.ndarray
    angle_breach: np.ndarray
    state_ages: np.ndarray
    cmd_lag: np.ndarray
    stale: np.ndarray
    lost: tuple[int, ...]
    stale_edges: tuple[bool, ...]
    not_following: np.ndarray | None = None
    foreign_ctl: dict[int, str] | None = None

    @property
    def worst_margin(self) -> float:
        return float(min(np.min(self.edge_margin), np.min(self.angle_margin)))

    def diagnostics(self, view: bool = False) -> dict[str, Any]:
        """The tick's diagnostics record (``view``: the fields the Foxglove view reads only,
        :func:`fleet.run.protocol.diagnostics_record`)."""
        return diagnostics_record(
            t=self.t, t_run=self.t_run, tick=self.k, lateness_s=self.lateness_s, missed=self.missed,
            compute_s=self.compute_s, out=self.out, controller=self.controller, edge_margin=self.edge_margin,
            angle_margin=self.angle_margin, edge_breach=self.edge_breach, angle_breach=self.angle_breach,
            state_ages=self.state_ages, cmd_lag=self.cmd_lag, lost=self.lost, stale_edges=self.stale_edges,
            not_following=self.not_following, foreign_ctl=self.foreign_ctl, view=view)


@dataclass(frozen=True)
class LoopOutcome:
    """How the loop ended: ``reason`` (``completed``, a signal name, ``breach``, ``agent_lost``,
    ``startup``, ``log_fault``), the fault (None unless exit 3), and the run window [s] (None
    when it never started)."""

    reason: str
    fault: Fault | None
    t0: float | None
    t_end: float | None
    ticks: int
    missed: int

    @property
    def started(self) -> bool:
        return self.t0 is not None


def robot_of(key: str) -> int | None:
    """Robot id of ``fleet/{fleet}/robot/{id}/{leaf}``, None if it is not such a key."""
    parts = key.split("/")
    if len(parts) != 5 or parts[2] != "robot":
        return None
    try:
        return int(parts[3])
    except ValueError:
        return None


class ControlLoop:
    """One run of the controller on an injected clock, transport and sink (module docstring).

    Parameters
    ----------
    core : the controller on the wire.
    settings : :class:`LoopSettings`.
    transport, clock, sink : the injected pieces.
    edges : [[id_i, id_j], ...] in config order (for events and stale edges).
    stop : set to end the run early (a signal); the run then stops as completed by that reason.
    observers : called with each :class:`TickRecord` after the tick is recorded.
    startup_check : called while waiting for the fleet; a returned line is a start-up fault.
    say : progress lines for a person (default: none).
    fault_check : asked after every tick and every wait (start-up, running, stopping); a
        returned :class:`Fault` (the log cannot be written) stops and e-stops every robot, and
        the run ends with exit 3.
    """

    def __init__(self, core: ControllerCore, settings: LoopSettings, transport: Transport, clock: Clock,
                 sink: RunSink, edges: Sequence[Sequence[int]], stop: StopFlag | None = None,
                 observers: Iterable[Callable[[TickRecord], None]] = (),
                 startup_check: Callable[[], str | None] | None = None,
                 say: Callable[[str], None] | None = None,
                 fault_check: Callable[[], Fault | None] | None = None) -> None:
        self.core = core
        self.settings = settings
        self.transport = transport
        self.clock = clock
        self.sink = sink
        self._received_many = received_many_of(sink)
        self.stop = stop if stop is not None else StopFlag()
        self.observers = list(observers)
        self.startup_check = startup_check
        self.say = say or (lambda text: None)
        self.ids = core.robot_ids
        self._robot_of_key: dict[str, int | None] = {}
        self.monitor = FleetMonitor(self.ids, edges, settings.on_agent_loss, settings.max_state_age_s,
                                    settings.on_not_following)
        self.breaches = BreachTracker(edges, self.ids)
        index = core.index
        self.policy = BreachPolicy(settings.on_breach, self.ids, edges,
                                   np.array([[index[i], index[j]] for i, j in edges], np.int64).reshape(-1, 2))
        self.fault_check = fault_check
        #: when a fault reported by ``fault_check`` was noticed [s]
        self.fault_t: float | None = None
        #: why the run ended early when it is neither a fault nor a signal (``breach``)
        self.end_reason: str | None = None
        self.estop_sent = False
        #: the robots' confirmation of the stop (from the first stop round on)
        self.confirm: StopConfirmation | None = None
        self.health = LoopHealth(self.ids, settings.max_state_age_s, settings.period)
        self.published = dict.fromkeys(self.ids, 0)
        self.reject_events = 0
        self.phase = "startup"
        self.fault: Fault | None = None
        self.schedule: TickSchedule | None = None
        self.t0: float | None = None
        self.t_end: float | None = None
        self.ticks = 0
        self.stop_sent = False
        self._cpu0 = 0.0
        self._follow_check_t = math.inf  # the next between-tick check of who follows [s]
        self._edge_margin: np.ndarray | None = None  # the last tick's (edge_weights)

    # ------------------------------------------------------------------ top level

    def run(self) -> LoopOutcome:
        """Start-up, ticks, stop; never raises for a fault of the run (it is in the outcome)."""
        failure = self.wait_for_fleet()
        if failure is not None:
            return failure
        self.run_ticks()
        self.stop_robots()
        return self.outcome()

    def outcome(self) -> LoopOutcome:
        if self.fault is not None:
            reason = self.fault.reason
        else:
            reason = self._end_reason()
        missed = self.schedule.missed if self.schedule is not None else 0
        return LoopOutcome(reason, self.fault, self.t0, self.t_end, self.ticks, missed)

    def _end_reason(self) -> str:
        return self.end_reason or self.stop.reason or "completed"

    def check_faults(self) -> bool:
        """Ask ``fault_check`` (once a fault is known, no more): True when the run has a fault.
        A new one is a ``fault`` event, with the run time it was noticed at."""
        if self.fault is None and self.fault_check is not None:
            fault = self.fault_check()
            if fault is not None:
                now = self.clock.now()
                self.fault, self.fault_t = fault, now
                self.sink.event(now, "fault", reason=fault.reason, message=fault.message, phase=self.phase,
                                t_run=(now - self.t0) if self.t0 is not None else None)
        return self.fault is not None

    # ------------------------------------------------------------------ start-up

    def wait_for_fleet(self) -> LoopOutcome | None:
        """Wait until every robot is alive with a state and the samples are handled as they come
        (the queue emptied within :data:`START_BACKLOG_PERIODS` periods); a :class:`LoopOutcome`
        if that does not happen within ``startup_timeout_s``."""
        clock = self.clock
        timeout = self.settings.startup_timeout_s
        deadline = clock.now() + timeout
        next_check = -math.inf
        samples = self.transport.samples
        behind_limit = START_BACKLOG_PERIODS / self.settings.rate_hz
        while not (self.monitor.ready and samples.backlog_s(clock.now()) <= behind_limit):
            if self.stop:
                self.sink.event(clock.now(), "stop", reason=self.stop.reason, ticks=0)
                return LoopOutcome(self.stop.reason, None, None, None, 0, 0)
            if self.check_faults():
                return LoopOutcome(self.fault.reason, self.fault, None, None, 0, 0)
            now = clock.now()
            problem = None
            if self.startup_check is not None and now >= next_check:  # a few times a second, not per batch
                problem = self.startup_check()
                next_check = now + MAX_WAIT_S
            now = clock.now()
            if problem is None and now >= deadline:
                problem = (startup_backlog_problem(samples.backlog_s(now), self.core.n, timeout) if self.monitor.ready
                           else self.monitor.startup_problem(timeout))
            if problem is not None:
                self.fault = Fault("startup", problem)
                self.sink.event(now, "fault", reason="startup", message=problem)
                return LoopOutcome("startup", self.fault, None, None, 0, 0)
            self.handle_all(clock.wait(self.transport.samples, min(MAX_WAIT_S, deadline - now)))
            self.sink.flush_point()
        return None

    # ------------------------------------------------------------------ running

    def run_ticks(self) -> None:
        clock, settings = self.clock, self.settings
        t0 = clock.now() + settings.start_delay_s  # off the agents' report phase (START_PHASE)
        self.t0 = t0
        self._cpu0 = time.process_time()
        self.core.start(t0)
        self.schedule = sched = TickSchedule(t0, settings.rate_hz, settings.n_ticks)
        self.phase = "running"
        self.sink.event(t0, "start", t0=t0, law=self.core.law_name, rate_hz=settings.rate_hz,
                        n_ticks=settings.n_ticks, duration_s=settings.duration_s,
                        on_agent_loss=settings.on_agent_loss, on_breach=settings.on_breach,
                        max_state_age_s=settings.max_state_age_s, ctl=self.core.ctl)
        samples = self.transport.samples
        guard = clock.guard_s
        # how early the core prepares a tick (0: never; only a core with work to prepare)
        ahead = getattr(clock, "prepare_s", 0.0) if self.core.prepares else 0.0
        prepared = None  # the tick time prepared for
        while not sched.done:
            if self.stop or self.fault is not None or self.end_reason is not None or self.check_faults():
                break
            now = clock.now()
            nxt = sched.next_time
            if now >= nxt:
                taken = sched.take(now)
                if taken is not None:
                    self._tick(now, *taken)
                continue
            if now >= self._follow_check_t:
                self._check_following(now)
                continue
            lead = guard + ahead if prepared != nxt else guard
            if ahead and prepared != nxt and nxt - now <= lead:
                c0 = time.perf_counter()
                self.core.prepare(nxt)  # from the states in so far; the tick replays those that come after
                # start early enough for the prediction to be done at the guard (twice its last time)
                ahead = max(clock.prepare_s, 2.0 * (time.perf_counter() - c0))
                prepared = nxt
                continue
            if nxt - now <= guard:
                if ahead and prepared == nxt:  # the samples are in: replay the robots they changed now,
                    self.core.prepare(nxt)  # while the loop would sleep, not at the tick
                clock.sleep_until(nxt)
                continue
            self.handle_all(clock.wait(samples, min(nxt - now - lead, MAX_WAIT_S,
                                                    max(self._follow_check_t - now, 0.0))))
        now = clock.now()
        self.t_end = sched.end_time if sched.done and now < sched.end_time + sched.period else now
        if sched.done:  # wait for the end of the last period, then stop
            self.pump_until(sched.end_time)

    def _tick(self, now: float, k: int, lateness: float) -> None:
        clock, core, sink = self.clock, self.core, self.sink
        c0 = time.perf_counter()
        out = core.control(now, self.monitor.edge_weights(now, self._edge_margin),  # the law at the tick time ...
                           scheduled=self.schedule.time_of(k))
        t_run = now - self.t0
        bounds = self._breach_flags(t_run, out)
        # on_breach, before anything is sent: a robot held at this tick (every robot under stop)
        # gets v = w = 0 now, not the command the law computed past its bound
        responses, end = self.policy.update(now, t_run, k, *self._live_breaches(*bounds[2:]))
        if self.policy.any_held:
            v, w = self.policy.apply(out.v, out.w)
            out = replace(out, v=v, w=w)
        stamp = clock.now()  # ... the commands stamped when they are sent
        messages = core.encode(stamp, out)
        compute_s = time.perf_counter() - c0
        self._publish(stamp, messages)
        self.ticks += 1
        record = self._record(now, k, lateness, compute_s, out, bounds)
        self._edge_margin = record.edge_margin
        sink.tick(record)
        for event in self.breaches.update(now, record.t_run, record.edge_breach, record.angle_breach,
                                          record.edge_margin):
            self._emit(event)
        self._following(now, record.not_following, record.state_ages)
        for event in responses:
            self._emit(event)
            self.say(f"breach at {record.t_run:.1f} s (tick {k}), on_breach: {self.policy.policy}: "
                     f"robots {format_id_list(event.fields['robots'])} commanded v = w = 0")
        if end:
            self.end_reason = "breach"
        for observe in self.observers:
            observe(record)
        sink.flush_point()
        core.after_tick()

    def _breach_flags(self, t_run: float, out: ControlOutput) -> tuple[np.ndarray, ...]:
        """(edge_margin, angle_margin, edge_breach, angle_breach) of the law's output at ``t_run``."""
        edge_margin, angle_margin = self.core.controller.margins(t_run, out.law)
        return (edge_margin, angle_margin, *breach_flags(out, edge_margin, angle_margin))

    def _live_breaches(self, edge_breach: np.ndarray, angle_breach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The breaches measured on live robots: the heading and the edges of a robot lost or not
        following (measured on a stale state, under ``on_agent_loss: continue``) are not what the
        breach policy acts on."""
        astray = self.monitor.lost | self.monitor.not_following.keys()
        if not astray:
            return edge_breach, angle_breach
        stale = np.asarray(self.monitor.stale_edges(), bool)
        return edge_breach & ~stale, angle_breach & ~np.isin(np.asarray(self.ids), sorted(astray))

    def _record(self, now: float, k: int, lateness: float, compute_s: float, out: ControlOutput,
                bounds: tuple[np.ndarray, ...]) -> TickRecord:
        core = self.core
        ctl = core.controller
        t_run = now - self.t0
        edge_margin, angle_margin, edge_breach, angle_breach = bounds
        ages = core.state_ages(now)
        stale, astray = self.health.update(ages, core.foreign())
        return TickRecord(now, t_run, k, lateness, compute_s, self.schedule.missed, out, ctl, edge_margin,
                          angle_margin, edge_breach, angle_breach, ages, core.command_lag(), stale,
                          tuple(sorted(self.monitor.lost)), tuple(self.monitor.stale_edges()), astray,
                          dict(core.foreign_ctl))

    # ------------------------------------------------------------------ following

    def _check_following(self, now: float) -> None:
        """Between ticks, when a robot's newest state passes ``max_state_age_s``: who follows."""
        ages = self.core.state_ages(now)
        self._following(now, not_following(ages, self.core.foreign(), self.settings.max_state_age_s), ages)

    def _following(self, now: float, mask: np.ndarray, ages: np.ndarray) -> None:
        """Robots that stop or resume following: events, a line, the fault under ``stop``; and
        when to look again between ticks."""
        events, fault = self.monitor.following(now, mask, ages, self.core.foreign_ctl)
        for event in events:
            self._emit(event)
            rid = event.fields["robot"]
            if event.name == "following":
                self.say(f"robot {rid} following again")
            elif fault is None:
                self.say(f"robot {rid} not following ({event.fields['message']}); controlling the others")
        if fault is not None and self.fault is None:
            self.fault = fault
        self._follow_check_t = self.monitor.next_check(now, mask, ages)

    # ------------------------------------------------------------------ samples

    def handle_all(self, items: list[Received]) -> None:
        """Handle a batch of samples in order: each run of states, truths and link batches at
        once (decoded, then recorded in one call to the sink, then the states to the
        controller; an in-process transport's rows of states, each), the others one by one
        between them."""
        data: list[Received] = []
        for item in items:
            if item.tag in _DATA_TAGS:
                data.append(item)
            else:
                if data:
                    self._handle_data(data)
                    data = []
                self.handle(item)
        if data:
            self._handle_data(data)

    def _handle_data(self, items: list[Received]) -> None:
        decoders = _DECODERS
        for item in items:
            decode = decoders.get(item.tag) if item.message is None else None
            if decode is not None:
                # decoded once, here: the controller, the digest and the log's publish time all use
                # it (an invalid payload stays undecoded: each consumer counts or rejects it). Not a
                # link batch: decoding builds a map per event, which its consumers would turn into
                # rows again (at 1,000 robots the maps and rows were a tenth of the controller's work)
                try:
                    item.message = decode(item.payload)
                except FleetError:
                    pass
        self._received_many(items)
        state, states = wire.STATE, wire.STATES
        for item in items:
            tag = item.tag
            if tag == state:
                self._on_state(item)
            elif tag == states:  # in process: decoded states of known robots (never rejected as malformed)
                self._take_states(item.t, item.message)

    def _robot(self, key: str) -> int | None:
        """The robot of a state key (cached for the fleet's own keys; others parsed each time)."""
        rid = self._robot_of_key.get(key)
        if rid is None:
            rid = robot_of(key)
            if rid in self.core.index:
                self._robot_of_key[key] = rid
        return rid

    def handle(self, item: Received) -> None:
        tag = item.tag
        if tag in _DATA_TAGS:
            self._handle_data([item])
        elif tag == TAG_ALIVE:
            rid = robot_of(item.key)
            for event in self.monitor.on_alive(item.t, rid, self.phase == "running"):
                self.core.rejoin(rid)
                self._emit(event)
                self.say(f"robot {rid} rejoined")
        elif tag == TAG_GONE:
            rid = robot_of(item.key)
            age = self.core.state_age(rid, item.t) if rid in self.core.index else float("nan")
            events, fault = self.monitor.on_gone(item.t, rid, self.phase == "running", age)
            for event in events:
                self._emit(event)
            if events and fault is None:
                self.say(f"robot {rid} lost (its liveliness token went away); controlling the others")
            if fault is not None and self.fault is None:
                self.fault = fault

    def _on_state(self, item: Received) -> None:
        """A state sample (decoded, recorded) to the controller and the fleet's monitors."""
        rid = self._robot(item.key)
        message = item.message  # decoded in process: the bytes are not needed (nor encoded)
        if self._take_state(item.t, rid, item.payload if message is None else b"", message) is False:
            self._state_rejected(item, rid)

    def _take_state(self, t: float, rid: int | None, payload: bytes, message: wire.State | None) -> bool | None:
        """Robot ``rid``'s state, received at ``t``, to the controller and the fleet's monitors;
        False when the controller rejected its payload as malformed."""
        link = self.core.links.get(rid)
        if link is None:
            return None
        rejected = link.states_rejected
        if self.core.on_state(t, rid, payload, message):
            self.monitor.on_state(rid)
            if self.confirm is not None:
                st = link.state
                self.confirm.on_state(t, self.core.index[rid], st.v, st.w, st.cmd_seq, st.stopped)
            return True
        return None if link.states_rejected == rejected else False

    def _take_states(self, t: float, rows: wire.StateRows) -> None:
        """:meth:`_take_state` of every state of ``rows``, received at ``t``, in one call to the
        controller and one to the monitor."""
        taken = self.core.on_states(t, rows.robot_ids, rows.states)
        self.monitor.on_states(taken)
        if self.confirm is not None:
            links, index, confirm = self.core.links, self.core.index, self.confirm
            for rid in taken:
                st = links[rid].state
                confirm.on_state(t, index[rid], st.v, st.w, st.cmd_seq, st.stopped)

    def _state_rejected(self, item: Received, rid: int) -> None:
        """Log why a state payload was rejected (the first :data:`MAX_REJECT_EVENTS`)."""
        if self.reject_events >= MAX_REJECT_EVENTS:
            return
        self.reject_events += 1
        try:
            wire.decode_state(item.payload)
            reason = "rejected"
        except FleetError as exc:
            reason = str(exc)[:120]
        self.sink.event(item.t, "state_rejected", robot=rid, reason=reason)

    def _emit(self, event: Event) -> None:
        self.sink.event(event.t, event.name, **event.fields)

    def pump(self, timeout: float) -> None:
        """Handle samples for ``timeout`` [s] (used while stopping and shutting down)."""
        self.pump_until(self.clock.now() + timeout)

    def pump_until(self, t: float) -> None:
        clock, samples = self.clock, self.transport.samples
        while True:
            remaining = t - clock.now()
            if remaining <= 0:
                self.handle_all(samples.drain())
                return
            self.handle_all(clock.wait(samples, min(remaining, MAX_WAIT_S)))
            self.sink.flush_point()

    # ------------------------------------------------------------------ stopping

    def send_stop(self, now: float) -> np.ndarray:
        """Zero commands to every robot, stamped ``now``; returns their seqs (n,), config order."""
        commands = self.core.stop_commands(now)
        self._publish(now, commands)
        return np.array([cmd.seq for _, _, cmd in commands], np.int64)

    def _publish(self, stamp: float, commands: list[tuple[int, bytes, wire.Command]]) -> None:
        """Publish every command of a burst first, then record them (stamped ``stamp``), also
        those sent before a put that failed."""
        sent: list[tuple[int, bytes, float, wire.Command]] = []
        try:
            self.transport.put_commands(commands, sent, self.clock.now)
            self.transport.end_burst()
        finally:
            published = self.published
            for rid, *_ in sent:
                published[rid] += 1
            self.sink.commands(stamp, sent)

    def send_estop(self, now: float, reason: str) -> None:
        self.estop_sent = True
        payload = msgpack.packb({"stamp": now, "reason": reason})
        self.transport.put_estop(payload)
        self.sink.estop(payload, now)

    def stop_event(self, now: float, reason: str, exit_code: int) -> None:
        t0, t_end = self.t0, self.t_end
        self.sink.event(now, "stop", reason=reason, t0=t0, t_end=t_end, ticks=self.ticks,
                        missed=self.schedule.missed if self.schedule else 0,
                        loop_s=(t_end - t0) if t0 is not None and t_end is not None else 0.0,
                        cpu_s=time.process_time() - self._cpu0, exit_code=exit_code,
                        lost=sorted(self.monitor.lost), not_following=sorted(self.monitor.not_following))

    def stop_robots(self) -> None:
        """The end of the run: stop event, e-stop on a fault, zero commands in STOP_ROUNDS rounds
        one period apart, the wait for every robot to confirm it stopped (:meth:`await_stops`),
        then :data:`LINGER_S` of recording the robots' last reports."""
        self.phase = "stopping"
        now = self.clock.now()
        if self.fault is not None:
            reason, code = self.fault.reason, 3
        else:
            reason, code = self._end_reason(), 0
        self.stop_event(now, reason, code)
        if self.fault is not None:
            self.send_estop(now, reason)
        for r in range(STOP_ROUNDS):
            if r:
                self.pump_until(now + r * self.settings.period)
            t = self.clock.now()
            seqs = self.send_stop(t)
            if self.confirm is None:
                self.confirm = StopConfirmation(self.ids, seqs, t, sorted(self.monitor.lost))
        self.stop_sent = True
        self.await_stops()
        self.pump(LINGER_S)
        self.check_faults()

    def await_stops(self) -> None:
        """Record until every robot (but a lost one) has confirmed the stop
        (:class:`~fleet.run.protocol.StopConfirmation`) or ``stop_timeout_s`` after the first stop
        round; then the ``stops_confirmed`` event (with the robots not confirmed). A fault
        noticed meanwhile e-stops the fleet."""
        confirm, clock, samples = self.confirm, self.clock, self.transport.samples
        deadline = confirm.t_sent + self.settings.stop_timeout_s
        while not confirm.done:
            if self.check_faults() and not self.estop_sent:
                self.send_estop(clock.now(), self.fault.reason)
            now = clock.now()
            if now >= deadline:
                break
            self.handle_all(clock.wait(samples, min(deadline - now, MAX_WAIT_S)))
            self.sink.flush_point()
        event = confirm.event(clock.now())
        self._emit(event)
        if not event.fields["confirmed"]:
            self.say(f"robots {format_id_list(event.fields['unconfirmed'])} did not confirm their stop "
                     f"within runtime.stop_timeout_s = {self.settings.stop_timeout_s:g} s")

    def counters(self, unrecorded: int = 0) -> dict[str, Any]:
        """What the controller counted (the ``counters`` event, the log's last record)."""
        links = self.core.links
        per_robot = {str(rid): {"commands_published": self.published[rid],
                                "states_received": links[rid].states_received,
                                "states_rejected": links[rid].states_rejected,
                                "states_stale": links[rid].states_stale} for rid in self.ids}
        return {"robots": per_robot,
                "commands_published": sum(self.published.values()),
                "states_rejected": sum(links[rid].states_rejected for rid in self.ids),
                "unrecorded": unrecorded,
                "queue_dropped": self.transport.samples.dropped}
