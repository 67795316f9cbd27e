"""The run protocol, once, for every sampled run: real time, virtual time and synthetic logs.

Pure pieces with explicit times (no clock, no I/O); :class:`fleet.run.loop.ControlLoop` drives
them, whatever clock and transport it is given.

- **Start rule.** The controller waits until every robot's agent is alive (liveliness token)
  and has sent a state, then starts its tick schedule :data:`START_PHASE` of a period later
  (:func:`schedule_start`); the edge bounds are fixed from the states held at that instant.
- **Schedule.** :func:`tick_count` ticks at ``t_k = t0 + k / rate_hz`` (:class:`TickSchedule`,
  no drift); a tick more than a period late is skipped and counted as missed. The run's window
  is ``[t0, t0 + n_ticks / rate_hz]``: a 5 s run at 10 Hz has 50 ticks in every mode.
- **Stop.** At the end (or on a fault) every robot gets :data:`STOP_ROUNDS` rounds of zero
  commands, one period apart; the loop then waits until every robot reports it has stopped
  (:class:`StopConfirmation`), at most ``runtime.stop_timeout_s``, and keeps recording for
  :data:`LINGER_S` after that.
- **Diagnostics.** One record per tick (:func:`diagnostics_record`, schema
  :data:`fleet.log.layout.DIAGNOSTICS_SCHEMA`).
- **Events.** Breaches of the prescribed bounds and their clearing (:class:`BreachTracker`),
  what ``runtime.on_breach`` does about them (:class:`BreachPolicy`), agents lost and rejoined,
  and robots that stop and resume following, under ``runtime.on_agent_loss``
  (:class:`FleetMonitor`), and the per-robot loop health: state age and command lag
  (:class:`LoopHealth`).
- **Following.** A robot *follows* the controller while its newest state is at most
  ``runtime.max_state_age_s`` old and does not report another controller's ``ctl``
  (:func:`not_following`). One that does not is an event, loop health, and a fault under
  ``stop``; the loop checks it at every tick and, between ticks, at the instant the oldest state
  would pass the age (:meth:`FleetMonitor.next_check`), so a frozen agent is noticed
  ``max_state_age_s`` after its last state, not up to a period later.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fleet.control.formation import ControlOutput, FormationController
from fleet.control.laws import EdgeWeights
from fleet.idlist import format_id_list

__all__ = [
    "START_PHASE", "STOP_ROUNDS", "LINGER_S", "DEFAULT_MAX_STATE_AGE_S", "DEFAULT_STOP_TIMEOUT_S",
    "RIGIDITY_TICK_EDGES", "BREACH_POLICIES", "REJOIN_MARGIN", "REJOIN_SETTLE_S", "REJOIN_ABORT_MARGIN",
    "REJOIN_RAMP_S", "CHECK_SLACK_S", "RECORD",
    "tick_count", "schedule_start", "TickSchedule",
    "Event", "finite_list", "breach_flags", "diagnostics_record", "VIEW_DIAGNOSTICS",
    "BreachTracker", "BreachPolicy", "FleetMonitor", "Fault", "LoopHealth", "StopConfirmation", "not_following",
    "OVERLOADED", "STALLED", "overload_fault", "START_BACKLOG_PERIODS", "startup_backlog_problem",
]

#: The controller starts its tick schedule this fraction of a period after it first holds a
#: state from every robot. Agents report on their own 100 ms cycles, phase-locked to the
#: controller's ticks; starting at the last first report would put that robot's reports right
#: at the ticks, racing each one (and losing: one period stale at every tick). Half a period
#: keeps every robot that started within a few tens of ms of the others away from the ticks.
START_PHASE = 0.5
#: Rounds of zero commands at the end of a run, one control period apart.
STOP_ROUNDS = 2
#: Time the loop keeps recording after the last stop round (the robots' last reports) [s].
LINGER_S = 0.2
#: A robot whose newest state is older than this is stale at a tick [s] (``runtime.max_state_age_s``).
DEFAULT_MAX_STATE_AGE_S = 1.0
#: The not-following policy of a run that measures (virtual time): events, flags and loop health
#: only, no fault and no change to the law (:class:`FleetMonitor`).
RECORD = "record"
#: A robot that follows again (or whose lost agent is back and reporting) is pulled by its edges
#: again over REJOIN_RAMP_S [s], and pulls a neighbour again, over as long, once their edge's
#: margin has been at least REJOIN_MARGIN for REJOIN_SETTLE_S [s], unless it falls below
#: REJOIN_ABORT_MARGIN on the way (:meth:`FleetMonitor.edge_weights`).
REJOIN_MARGIN = 0.8
REJOIN_SETTLE_S = 1.0
REJOIN_ABORT_MARGIN = 0.5
REJOIN_RAMP_S = 2.0
#: A between-tick check of the state ages runs this long after the oldest state passes the age
#: [s], so that it is past it (the criterion is strict) whatever the clock's resolution.
CHECK_SLACK_S = 1e-3
#: Longest wait at the end of a run for every robot to report it has stopped [s]
#: (``runtime.stop_timeout_s``): an AmigoBot at full speed needs w_max / decel_w = 2.1 s to stop
#: turning; reports every 0.1 s and the link's delays come on top.
DEFAULT_STOP_TIMEOUT_S = 3.0
#: ``runtime.on_breach``: stop every robot at the first breach, hold the robots of breached edges
#: and headings, or go on (:class:`BreachPolicy`).
BREACH_POLICIES = ("stop", "hold", "continue")
#: The diagnostics' ``rigidity_eig`` is computed at every tick of a formation of up to this many
#: edges (a dense eigensolve, at most about 0.15 ms); a larger formation's at every
#: ceil(edges / this)-th tick, null between (a sparse eigensolve costs about 0.4 ms at 197 edges,
#: 3.5 ms at 1997: about 0.1 ms per tick either way).
RIGIDITY_TICK_EDGES = 64


# ------------------------------------------------------------------ schedule


def tick_count(duration_s: float, rate_hz: float) -> int:
    """Ticks of a run: ``round(duration_s * rate_hz)``, at least 1."""
    return max(1, int(round(duration_s * rate_hz)))


def schedule_start(t_ready: float, rate_hz: float, phase: float = START_PHASE) -> float:
    """t0 of the schedule for a fleet ready (every robot alive with a state) at ``t_ready`` [s]."""
    return t_ready + phase / rate_hz


class TickSchedule:
    """Absolute tick times ``t_k = t0 + k / rate_hz``, ``k = 0 .. n_ticks - 1``.

    Times never accumulate drift: each is computed from ``t0``. :meth:`take` claims the tick
    due at a time: a tick is run late as long as it is less than one period late; when the next
    slot has begun too, the late ones are skipped (counted in ``missed``) and the newest slot
    runs.
    """

    def __init__(self, t0: float, rate_hz: float, n_ticks: int) -> None:
        self.t0 = float(t0)
        self.rate = float(rate_hz)
        self.period = 1.0 / self.rate
        self.n = int(n_ticks)
        self.k = 0  # next tick to run
        self.missed = 0

    def time_of(self, k: int) -> float:
        """Scheduled time of tick k [s]: ``t0 + k * period``, the same arithmetic as the agents'
        report cycle (``start + k * report_period_s``), so a tick meant to coincide with a report
        (``start_delay_s = 0``) does to the last bit."""
        return self.t0 + k * self.period

    @property
    def next_time(self) -> float:
        return self.time_of(self.k)

    @property
    def end_time(self) -> float:
        """When the last tick's period ends, ``t0 + n_ticks / rate_hz`` [s]: the run's end."""
        return self.time_of(self.n)

    @property
    def done(self) -> bool:
        return self.k >= self.n

    def take(self, now: float) -> tuple[int, float] | None:
        """Claim the tick to run at ``now`` (>= :attr:`next_time`): ``(k, lateness_s)``.

        None when every remaining tick was skipped (the run is over).
        """
        due = int(math.floor((now - self.t0) * self.rate + 1e-9))
        if due > self.k:
            skip = min(due, self.n) - self.k
            self.missed += skip
            self.k += skip
        if self.k >= self.n:
            return None
        k = self.k
        self.k += 1
        return k, now - self.time_of(k)


# ------------------------------------------------------------------ records


@dataclass(frozen=True)
class Event:
    """A run event: time [s], name (see :data:`fleet.log.layout.EVENT_SCHEMA`) and fields."""

    t: float
    name: str
    fields: dict[str, Any] = field(default_factory=dict)


def finite_list(a) -> list:
    """A float array as a JSON list, non-finite values as None (a tick's record of 1,000
    robots holds some 20,000 floats: the common all-finite array is one ``tolist``)."""
    a = np.asarray(a, float)
    if np.isfinite(a).all():
        return a.tolist()
    return [x if math.isfinite(x) else None for x in a.tolist()]


def breach_flags(out: ControlOutput, edge_margin: np.ndarray, angle_margin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edges and robots outside their prescribed bounds: the law's own flags or a margin <= 0."""
    law = out.law
    edge = np.asarray(law.edge_breach, bool) | ~(edge_margin > 0.0)
    angle = np.asarray(law.angle_breach, bool) | ~(angle_margin > 0.0)
    return edge, angle


def _layers(out: ControlOutput) -> dict[str, Any]:
    """Diagnostics of the latency compensation and the safety layer, when they are on."""
    extra: dict[str, Any] = {}
    if out.compensation is not None:
        c = out.compensation
        extra.update(horizon_s=finite_list(c.horizon_s), downlink_est_s=finite_list(c.downlink_s),
                     uplink_est_s=finite_list(c.uplink_s))
    if out.safety is not None:
        extra.update(safety_scale=finite_list(out.safety.scale),
                     safety_guarded=np.asarray(out.safety.guarded).tolist())
    return extra


def diagnostics_record(*, t: float, t_run: float, tick: int, lateness_s: float, missed: int, compute_s: float,
                       out: ControlOutput, controller: FormationController, edge_margin: np.ndarray,
                       angle_margin: np.ndarray, edge_breach: np.ndarray, angle_breach: np.ndarray,
                       state_ages: np.ndarray, cmd_lag: np.ndarray, lost: Sequence[int],
                       stale_edges: Sequence[bool], not_following: np.ndarray | None = None,
                       foreign_ctl: dict[int, str] | None = None, view: bool = False) -> dict[str, Any]:
    """One tick's diagnostics record (:data:`fleet.log.layout.DIAGNOSTICS_SCHEMA`); robots not
    following and the other controllers robots report are sparse (ids; id -> ctl).

    ``view``: only the fields the Foxglove view reads (:data:`VIEW_DIAGNOSTICS`), for its sinks:
    not the rigidity eigenvalue (a sparse eigensolve every few ticks of a large formation), the
    barrier internals, the commands or the layers' diagnostics."""
    law = out.law
    ppc = controller.setup.ppc
    beta = ppc.beta(t_run)
    bounds = controller.bounds
    record = {
        "t": t, "t_run": t_run, "tick": tick, "lateness_s": lateness_s, "missed": missed,
        "distance_errors": finite_list(law.distance_errors),
        "alpha_upper": finite_list(bounds.alpha_upper(beta)),
        "alpha_lower": finite_list(bounds.alpha_lower(beta)),
        "theta_error": finite_list(law.theta_error),
        "theta_bound": (finite_list(ppc.theta_max * ppc.beta_theta(t_run)) if controller.law.heading_envelope
                        else [None] * len(law.theta_error)),
        "edge_margin": finite_list(edge_margin), "angle_margin": finite_list(angle_margin),
        "state_ages": finite_list(state_ages), "cmd_lag": np.asarray(cmd_lag, np.int64).tolist(),
        "edge_breach": np.asarray(edge_breach, bool).tolist(),
        "angle_breach": np.asarray(angle_breach, bool).tolist(),
        "lost": list(lost), "stale_edges": list(stale_edges),
        "foreign_ctl": {str(rid): ctl for rid, ctl in (foreign_ctl or {}).items()},
        **_poses(out),
    }
    if view:
        return record
    record.update({
        "compute_s": compute_s, "z": finite_list(law.z), "sigma": finite_list(law.sigma),
        "v": finite_list(out.v), "w": finite_list(out.w),
        "saturated": np.asarray(out.saturated, bool).tolist(),
        "rigidity_eig": _rigidity_eig(out, controller, tick),
        "not_following": ([] if not_following is None or not not_following.any() else
                          [controller.setup.robot_ids[k] for k in np.flatnonzero(not_following).tolist()]),
        **_layers(out),
    })
    return record


#: The diagnostics fields the Foxglove view reads (``diagnostics_record(view=True)``).
VIEW_DIAGNOSTICS = ("t", "t_run", "tick", "lateness_s", "missed", "distance_errors", "alpha_upper", "alpha_lower",
                    "theta_error", "theta_bound", "edge_margin", "angle_margin", "state_ages", "cmd_lag",
                    "edge_breach", "angle_breach", "lost", "stale_edges", "foreign_ctl", "poses")


def _rigidity_eig(out: ControlOutput, controller: FormationController, tick: int) -> float | None:
    """lambda_min(R R^T) of the poses the law ran on [m^2] (None when they are not known, not
    finite, or on a tick a large formation skips: :data:`RIGIDITY_TICK_EDGES`)."""
    gram = controller.rigidity
    every = -(-gram.n_edges // RIGIDITY_TICK_EDGES)
    if out.poses is None or tick % every:
        return None
    value = float(gram.min_eigenvalue(np.asarray(out.poses, float)[None, :, :2])[0])
    return value if math.isfinite(value) else None


def _poses(out: ControlOutput) -> dict[str, Any]:
    """The poses the law ran on, (n, 3) as rows [x, y, theta], when the output carries them."""
    if out.poses is None:
        return {}
    a = np.asarray(out.poses, float)
    if np.isfinite(a).all():  # the common case: one conversion, no loop over robots
        return {"poses": a.tolist()}
    return {"poses": [finite_list(row) for row in a]}


# ------------------------------------------------------------------ monitors


class BreachTracker:
    """Edges and headings outside their prescribed bounds, as events when they change.

    ``edges`` : [[id_i, id_j], ...] in config order; ``robot_ids`` in config order.
    """

    def __init__(self, edges: Sequence[Sequence[int]], robot_ids: Sequence[int]) -> None:
        self.edges = [list(e) for e in edges]
        self.robot_ids = tuple(robot_ids)
        self.edge = np.zeros(len(self.edges), bool)
        self.angle = np.zeros(len(self.robot_ids), bool)
        self.first_breach_t: float | None = None

    def update(self, t: float, t_run: float, edge_breach: np.ndarray, angle_breach: np.ndarray,
               edge_margin: np.ndarray) -> list[Event]:
        """The events of one tick: ``barrier_breach``/``barrier_cleared`` (edges) and
        ``angle_breach``/``angle_cleared`` (robots)."""
        events = []
        new = edge_breach & ~self.edge
        if new.any():
            idx = np.flatnonzero(new)
            events.append(Event(t, "barrier_breach", {"t_run": t_run, "edges": [self.edges[i] for i in idx],
                                                      "margins": finite_list(edge_margin[idx])}))
        cleared = ~edge_breach & self.edge
        if cleared.any():
            events.append(Event(t, "barrier_cleared", {"t_run": t_run,
                                                       "edges": [self.edges[i] for i in np.flatnonzero(cleared)]}))
        new = angle_breach & ~self.angle
        if new.any():
            events.append(Event(t, "angle_breach", {"t_run": t_run,
                                                    "robots": [self.robot_ids[i] for i in np.flatnonzero(new)]}))
        cleared = ~angle_breach & self.angle
        if cleared.any():
            events.append(Event(t, "angle_cleared", {"t_run": t_run,
                                                     "robots": [self.robot_ids[i] for i in np.flatnonzero(cleared)]}))
        if self.first_breach_t is None and (edge_breach.any() or angle_breach.any()):
            self.first_breach_t = t
        self.edge = np.asarray(edge_breach, bool).copy()
        self.angle = np.asarray(angle_breach, bool).copy()
        return events


def not_following(state_ages: np.ndarray, foreign: np.ndarray | None, max_state_age_s: float) -> np.ndarray:
    """(n,) bool: robots not following the controller -- a newest state older than
    ``max_state_age_s`` [s] (or none: age inf), or (``foreign``, (n,) bool) one that reports
    another controller."""
    stale = ~(np.asarray(state_ages, float) <= max_state_age_s)
    return stale if foreign is None else stale | np.asarray(foreign, bool)


class BreachPolicy:
    """What ``runtime.on_breach`` makes of a tick's breaches (:func:`breach_flags`).

    - ``continue``: nothing (the run measures the damage).
    - ``stop``: at the first tick with a breach, every robot is held and the run ends
      (``stopped_by: breach``): that tick already sends v = w = 0 (the loop asks before it
      publishes, so the command the law computed past its bound is never sent), and the stop
      rounds follow.
    - ``hold``: the robots of the breached edges (both ends) and of the breached headings are held:
      commanded v = w = 0 from that tick on, to the end of the run. The law runs on for the
      others, with the held robots as fixed neighbours at their reported poses; in a rigid
      formation their edges to a held robot then break in turn as the others move on (with a
      moving reference, every robot connected to a held one, so the whole fleet stops, robot by
      robot) and those robots are held too; the law is never asked to drive a robot across a
      broken bound. When every robot is held the run ends as under ``stop``.

    Each tick that holds robots is a ``breach_response`` event (policy, tick, robots, edges and
    headings that caused it). ``edge_index`` : (l, 2) robot indices of the edges, config order.
    """

    def __init__(self, policy: str, robot_ids: Sequence[int], edges: Sequence[Sequence[int]],
                 edge_index: np.ndarray) -> None:
        if policy not in BREACH_POLICIES:
            raise ValueError(f"on_breach must be one of {BREACH_POLICIES} (got {policy!r})")
        self.policy = policy
        self.robot_ids = tuple(robot_ids)
        self.edges = [list(e) for e in edges]
        self.edge_index = np.asarray(edge_index, np.int64).reshape(-1, 2)
        #: (n,) robots commanded v = w = 0 from the next tick on
        self.held = np.zeros(len(self.robot_ids), bool)
        self.any_held = False
        self.first_tick: int | None = None

    def update(self, t: float, t_run: float, tick: int, edge_breach: np.ndarray,
               angle_breach: np.ndarray) -> tuple[list[Event], bool]:
        """One tick's breaches: ``(events, end_the_run)``."""
        if self.policy == "continue":
            return [], False
        edge_breach = np.asarray(edge_breach, bool)
        angle_breach = np.asarray(angle_breach, bool)
        if not (edge_breach.any() or angle_breach.any()):
            return [], False
        if self.policy == "stop":
            touched = np.ones(len(self.robot_ids), bool)
        else:
            touched = angle_breach.copy()
            ends = self.edge_index[edge_breach]
            touched[ends[:, 0]] = True
            touched[ends[:, 1]] = True
        new = touched & ~self.held
        if not new.any():
            return [], False
        if self.first_tick is None:
            self.first_tick = tick
        self.held |= new
        self.any_held = True
        edges, headings = edge_breach, angle_breach
        if self.policy == "hold":  # what caused this tick's holds
            edges = edge_breach & (new[self.edge_index[:, 0]] | new[self.edge_index[:, 1]])
            headings = angle_breach & new
        event = Event(t, "breach_response", {
            "policy": self.policy, "tick": tick, "t_run": t_run,
            "robots": [self.robot_ids[i] for i in np.flatnonzero(new)],
            "edges": [self.edges[i] for i in np.flatnonzero(edges)],
            "headings": [self.robot_ids[i] for i in np.flatnonzero(headings)],
            "held": int(np.count_nonzero(self.held)),
        })
        return [event], bool(self.held.all())

    def apply(self, v: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The commands (n,) with the held robots' set to zero [m/s, rad/s]."""
        if not self.any_held:
            return v, w
        return np.where(self.held, 0.0, v), np.where(self.held, 0.0, w)


class StopConfirmation:
    """Which robots have confirmed the stop at the end of a run.

    A robot confirms with a state received after the first stop round that shows it at rest
    under the stop -- ``v = w = 0`` while executing a stop command (``cmd_seq`` >= the first stop
    command's ``stop_seq``) -- or held by its firmware (``stopped``: watchdog or e-stop). Robots
    whose agent is lost cannot confirm: they are unconfirmed, and not waited for.

    robot_ids : config order; stop_seq : (n,) seq of each robot's first stop command;
    t_sent : when it was sent [s]; lost : robot ids whose agent is gone.
    """

    def __init__(self, robot_ids: Sequence[int], stop_seq: np.ndarray, t_sent: float,
                 lost: Sequence[int] = ()) -> None:
        self.robot_ids = tuple(robot_ids)
        self.stop_seq = np.asarray(stop_seq, np.int64)
        self.t_sent = float(t_sent)
        self.lost = frozenset(lost)
        self.pending = np.array([rid not in self.lost for rid in self.robot_ids], bool)
        self.remaining = int(np.count_nonzero(self.pending))
        self.t_last: float | None = None  # the last confirmation [s]

    def on_state(self, t: float, k: int, v: float, w: float, cmd_seq: int, stopped: bool) -> None:
        """A state of robot index ``k`` received at ``t`` [s]."""
        if not self.pending[k]:
            return
        if stopped or (v == 0.0 and w == 0.0 and cmd_seq >= self.stop_seq[k]):
            self.pending[k] = False
            self.remaining -= 1
            self.t_last = t

    @property
    def done(self) -> bool:
        """No robot left to wait for."""
        return self.remaining == 0

    def unconfirmed(self) -> list[int]:
        """Robot ids not confirmed (those still pending and the lost ones), config order."""
        return [rid for k, rid in enumerate(self.robot_ids) if self.pending[k] or rid in self.lost]

    def event(self, t: float) -> Event:
        """The ``stops_confirmed`` event at the end of the wait (``t`` [s])."""
        unconfirmed = self.unconfirmed()
        waited = (self.t_last if not unconfirmed and self.t_last is not None else t) - self.t_sent
        return Event(t, "stops_confirmed", {"confirmed": not unconfirmed, "unconfirmed": unconfirmed,
                                            "lost": sorted(self.lost), "wait_s": max(waited, 0.0)})


@dataclass(frozen=True)
class Fault:
    """Why a run must stop with exit 3: a reason (``agent_lost``, ``startup``, ...) and one line."""

    reason: str
    message: str


#: The fault reason (``stopped_by``) of a controller that cannot keep up with its samples.
OVERLOADED = "overloaded"
#: ... and of one whose loop did not run for most of that time
STALLED = "stalled"


#: The start rule's last condition: the controller's queue emptied within this many periods. A
#: controller starved of CPU while its agents came up holds seconds of samples; starting on them,
#: it never caught up (1,000 robots: stopped overloaded 1.0 s after the start, twice in three).
START_BACKLOG_PERIODS = 1.0


def startup_backlog_problem(backlog_s: float, robots: int, timeout_s: float) -> str:
    """The one line for a fleet that came up but whose samples the controller did not catch up
    with (:data:`START_BACKLOG_PERIODS`) within ``runtime.startup_timeout_s``."""
    return (f"the controller cannot keep up with the samples of {robots} robots: every robot came up, but its "
            f"queue was {backlog_s:.1f} s behind at runtime.startup_timeout_s = {timeout_s:g} s")


def overload_fault(backlog_s: float, max_state_age_s: float, robots: int, stalled_s: float = 0.0) -> Fault | None:
    """The fault of a controller that has not caught up with its incoming samples for longer than
    ``max_state_age_s`` (``backlog_s``: since it last emptied its queues [s]); None while it
    keeps up.

    A controller that keeps up empties its queues between the agents' bursts, many times a
    period; one that has not for a whole ``max_state_age_s`` takes in samples more slowly than
    they come and falls further behind, and is named as the cause (the robots' states, handled
    ever later, would next look like robots not following). Half of it was too little: a
    100-robot compensated run beside two busy processes, which recovers from its lags and
    completes every tick, was stopped once in three seeds.

    ``stalled_s``: the longest the loop went without looking at its queues meanwhile. When that
    is most of the backlog the loop did not come round at all (its process got no CPU, was
    blocked, or one step of it took that long: seen for 0.95 s beside two busy processes, the
    agents reporting on time throughout; a 0.63 s one was a delay fit), and the fault says so
    (``stalled``) rather than blame the fleet's size."""
    if not backlog_s > max_state_age_s:
        return None
    limit = f"runtime.max_state_age_s = {max_state_age_s:g} s"
    if stalled_s >= 0.5 * backlog_s:
        return Fault(STALLED, f"the controller's loop stalled for {stalled_s:.1f} s (no CPU for it, blocked, or one "
                              f"step that long): the states of its {robots} robots are {backlog_s:.1f} s old "
                              f"({limit}); every robot stopped")
    return Fault(OVERLOADED, f"the controller cannot keep up with the samples of {robots} robots: behind for "
                             f"{backlog_s:.1f} s ({limit}); every robot stopped")


class FleetMonitor:
    """Which agents are up, which are lost, which robots follow, and what ``runtime.on_agent_loss``
    makes of it.

    ``on_alive``/``on_gone`` take the liveliness changes; while the run is not running they only
    update who is alive. A loss while running is an ``agent_lost`` event; under ``stop`` it is a
    :class:`Fault` (every robot stopped and e-stopped, exit 3), under ``continue`` the run goes
    on and the robot rejoins when its token comes back (``agent_rejoined``).

    :meth:`following` takes which robots follow (:func:`not_following`) while running: a robot
    that stops following is a ``not_following`` event (``reason`` ``state_age`` or
    ``foreign_ctl``); under ``not_following_policy`` (default: ``policy``) ``stop`` it is a
    :class:`Fault`, under ``continue`` its edges are flagged stale and cut from the law
    (:meth:`edge_weights`) and it rejoins with a ``following`` event when it follows again, and
    under ``record`` (a virtual run, which measures) it is the events and the flags alone: the
    law runs as it would without them. A lost robot is left to ``agent_lost``, and a
    rejoined one is not judged until its first new state. :meth:`edge_weights` keeps the law's
    edges from pulling robots towards one that is lost or not following.
    """

    def __init__(self, robot_ids: Sequence[int], edges: Sequence[Sequence[int]], policy: str,
                 max_state_age_s: float = DEFAULT_MAX_STATE_AGE_S, not_following_policy: str | None = None) -> None:
        self.robot_ids = tuple(robot_ids)
        self.wanted = frozenset(self.robot_ids)
        self.edges = [list(e) for e in edges]
        self.policy = policy
        self.not_following_policy = not_following_policy or policy
        self._cut = self.not_following_policy != RECORD
        self.max_state_age_s = float(max_state_age_s)
        self.alive: set[int] = set()
        self.has_state: set[int] = set()
        self.lost: set[int] = set()
        #: robots not following, with the time each stopped following [s]
        self.not_following: dict[int, float] = {}
        self.rejoining: set[int] = set()
        # the law's edge weights (edge_weights)
        self._index = {rid: k for k, rid in enumerate(self.robot_ids)}
        self._edge_i = np.array([self._index.get(i, 0) for i, _ in self.edges], np.int64)
        self._edge_j = np.array([self._index.get(j, 0) for _, j in self.edges], np.int64)
        edges_of: dict[int, list[int]] = {rid: [] for rid in self.robot_ids}
        for e, pair in enumerate(self.edges):  # one pass (robots x edges took 0.25 s at 1,000 robots)
            for rid in dict.fromkeys(pair):
                if rid in edges_of:
                    edges_of[rid].append(e)
        self._edges_of = {rid: np.array(es, np.int64) for rid, es in edges_of.items()}
        self._edge_start = np.full(len(self.edges), np.inf)  # when each edge began to come back [s]
        self._edge_settled = np.full(len(self.edges), np.inf)  # since when its margin is REJOIN_MARGIN [s]
        self._back: dict[int, float] = {}  # following again since a time [s], edges still coming back
        self._returning: set[int] = set()  # lost: back once they are and have reported

    @property
    def ready(self) -> bool:
        """Every robot alive and with a state: the start rule's condition."""
        return (self.alive & self.has_state) >= self.wanted

    def startup_problem(self, timeout_s: float) -> str:
        """The one line for a fleet that did not come up within ``timeout_s``."""
        missing = sorted(self.wanted - (self.alive & self.has_state))
        detail = []
        no_token = sorted(self.wanted - self.alive)
        no_state = sorted((self.wanted & self.alive) - self.has_state)
        if no_token:
            detail.append(f"no liveliness token from {format_id_list(no_token)}")
        if no_state:
            detail.append(f"no state from {format_id_list(no_state)}")
        who = ("robot " if len(missing) == 1 else "robots ") + format_id_list(missing)
        return (f"{who} never came up within runtime.startup_timeout_s = {timeout_s:g} s "
                f"({'; '.join(detail)})")

    def on_state(self, rid: int) -> None:
        self.has_state.add(rid)
        if self.rejoining:
            self.rejoining.discard(rid)

    def on_states(self, rids: list[int]) -> None:
        """:meth:`on_state` of each robot of ``rids``."""
        self.has_state.update(rids)
        if self.rejoining:
            self.rejoining.difference_update(rids)

    def on_alive(self, t: float, rid: int, running: bool) -> list[Event]:
        if rid not in self.wanted:
            return []
        self.alive.add(rid)
        if running and rid in self.lost:
            self.lost.discard(rid)
            self.rejoining.add(rid)
            return [Event(t, "agent_rejoined", {"robot": rid})]
        return []

    def on_gone(self, t: float, rid: int, running: bool, state_age_s: float) -> tuple[list[Event], Fault | None]:
        if rid not in self.wanted:
            return [], None
        self.alive.discard(rid)
        if not running or rid in self.lost:
            return [], None
        self.lost.add(rid)
        self._returning.add(rid)
        event = Event(t, "agent_lost", {"robot": rid, "policy": self.policy, "state_age_s": state_age_s,
                                        "edges": [e for e in self.edges if rid in e]})
        if self.policy == "continue":
            return [event], None
        return [event], Fault("agent_lost", f"robot {rid} lost (its agent's liveliness token went away); "
                                            f"every robot stopped")

    def stale_edges(self) -> list[bool]:
        """Per edge: it touches a lost robot or one not following."""
        bad = self.lost | self.not_following.keys()
        if not bad:  # every tick of a healthy run: no per-edge Python
            return [False] * len(self.edges)
        return [i in bad or j in bad for i, j in self.edges]

    def edge_weights(self, t: float, edge_margin: np.ndarray | None) -> EdgeWeights | None:
        """Each edge's pull on each of its robots at ``t`` [s] (the law's ``weights``,
        :mod:`fleet.control.laws`), or None while every robot is trusted (the law as always).

        ``edge_margin`` : (l,) the edges' margins at the last tick (None before the first).

        A robot is *untrusted* while it is lost, not following (not under ``record``), or back
        from being lost without a new state yet: its edges pull neither it nor its neighbours
        (under ``continue`` they are not dragged towards its stale pose, and the commands it
        will find when it wakes up are the reference's, not ones computed from that pose). Once
        it follows again its own edges pull it back in over :data:`REJOIN_RAMP_S`, and each edge
        comes back to the neighbour, over :data:`REJOIN_RAMP_S` too, once the edge's margin has been
        at least :data:`REJOIN_MARGIN` for :data:`REJOIN_SETTLE_S` (the robot is back in its place);
        an edge whose margin falls below :data:`REJOIN_ABORT_MARGIN` on the way stops pulling the
        neighbour again. Every ramp's rate enters the law's theta_id-dot."""
        self._start_returns(t)
        untrusted = self.lost | self.rejoining
        if self._cut:
            untrusted = untrusted | self.not_following.keys()
        if not untrusted and not self._back:
            return None
        n = len(self.robot_ids)
        index = self._index
        bad, back = np.zeros(n, bool), np.zeros(n, bool)
        bad[[index[r] for r in untrusted]] = True
        returning = self._back.keys() - untrusted
        back[[index[r] for r in returning]] = True
        own, own_rate = np.ones(n), np.zeros(n)  # a robot's own edges' pull on it
        for rid in returning:
            k, ramp = index[rid], (t - self._back[rid]) / REJOIN_RAMP_S
            own[k], own_rate[k] = (ramp, 1.0 / REJOIN_RAMP_S) if ramp < 1.0 else (1.0, 0.0)
        own[bad] = 0.0
        own_rate[bad] = 0.0
        ei, ej = self._edge_i, self._edge_j
        bi, bj, ki, kj = bad[ei], bad[ej], back[ei], back[ej]
        start, settled = self._edge_start, self._edge_settled
        if edge_margin is not None:
            margin = np.asarray(edge_margin, float)
            settled[:] = np.where((margin >= REJOIN_MARGIN) & ~bi & ~bj, np.minimum(settled, t), np.inf)
            start[margin < REJOIN_ABORT_MARGIN] = np.inf  # it went astray again: its pull waits again
            ready = (ki | kj) & ~bi & ~bj & (t - settled >= REJOIN_SETTLE_S) & np.isinf(start)
            start[ready] = t
        ramp = np.clip((t - start) / REJOIN_RAMP_S, 0.0, 1.0)  # 0 until started (start inf)
        ramp_rate = np.where((ramp > 0.0) & (ramp < 1.0), 1.0 / REJOIN_RAMP_S, 0.0)
        ends = []
        for mine, other_bad, other_back in ((ei, bj, kj), (ej, bi, ki)):
            by_other = np.where(other_bad, 0.0, np.where(other_back, ramp, 1.0))
            by_other_rate = np.where(other_back & ~other_bad, ramp_rate, 0.0)
            own_less = own[mine] <= by_other
            ends.append((np.where(own_less, own[mine], by_other), np.where(own_less, own_rate[mine], by_other_rate)))
        (at_i, rate_i), (at_j, rate_j) = ends
        for rid in returning:  # back in full once it and all its edges have ramped in
            mine = self._edges_of[rid]
            if own[index[rid]] >= 1.0 and (ramp[mine] >= 1.0).all():
                del self._back[rid]
                start[[e for e in mine.tolist() if not (back[ei[e]] and back[ej[e]])]] = np.inf
        return EdgeWeights(at_i, at_j, rate_i, rate_j)

    def _start_returns(self, t: float) -> None:
        """Robots back from being lost that have reported since: back from ``t``."""
        if self._returning:
            for rid in list(self._returning):
                if rid not in self.lost and rid not in self.rejoining:
                    self._returning.discard(rid)
                    self._back[rid] = t

    def following(self, t: float, mask: np.ndarray, state_ages: np.ndarray,
                  foreign_ctl: dict[int, str]) -> tuple[list[Event], Fault | None]:
        """Take which robots do not follow at ``t`` [s] (``mask`` (n,) bool, :func:`not_following`;
        ``state_ages`` (n,) [s]; ``foreign_ctl``: robot id -> the other controller its newest
        state reports): ``not_following`` and ``following`` events, and the fault under ``stop``."""
        ids = self.robot_ids
        if not mask.any():
            if not self.not_following:
                return [], None
            now: set[int] = set()
        else:
            now = {ids[k] for k in np.flatnonzero(mask).tolist()} - self.lost - self.rejoining
        events = []
        for rid in sorted(self.not_following.keys() - now):
            since = self.not_following.pop(rid)
            if rid not in self.lost:  # a lost robot is agent_lost's: it rejoins with agent_rejoined
                events.append(Event(t, "following", {"robot": rid, "not_following_s": t - since}))
                if self._cut:
                    self._back[rid] = t
        new = sorted(now - self.not_following.keys())
        if not new:
            return events, None
        index = self._index
        details = []
        by_reason: dict[tuple[str, str | None], list[tuple[int, float]]] = {}  # the fault's line, grouped
        for rid in new:
            self.not_following[rid] = t
            age = float(state_ages[index[rid]])
            other = foreign_ctl.get(rid)
            if other is not None:
                reason, detail = "foreign_ctl", f"its reports show controller {other}, not this one"
            elif math.isfinite(age):
                reason = "state_age"
                detail = f"newest state {age:.2f} s old (runtime.max_state_age_s = {self.max_state_age_s:g} s)"
            else:
                reason, detail = "state_age", "no state received"
            details.append(detail)
            by_reason.setdefault((reason if math.isfinite(age) or other else "none", other), []).append((rid, age))
            events.append(Event(t, "not_following", {
                "robot": rid, "reason": reason, "state_age_s": age, "ctl": other,
                "policy": self.not_following_policy, "edges": [self.edges[e] for e in self._edges_of[rid].tolist()],
                "message": detail}))
        if self.not_following_policy in ("continue", RECORD):
            return events, None
        if len(new) == 1:
            return events, Fault("not_following", f"robot {new[0]} not following: {details[0]}; every robot stopped")
        # many robots (an agent of hundreds that fell behind): one clause per reason, ids as ranges
        clauses = []
        for (reason, other), rows in by_reason.items():
            who = ("robot " if len(rows) == 1 else "robots ") + format_id_list([rid for rid, _ in rows])
            if other is not None:
                clauses.append(f"{who}: reports show controller {other}, not this one")
            elif reason == "none":
                clauses.append(f"{who}: no state received")
            else:
                lo, hi = min(a for _, a in rows), max(a for _, a in rows)
                ages = f"{lo:.2f} s" if f"{lo:.2f}" == f"{hi:.2f}" else f"{lo:.2f}-{hi:.2f} s"
                clauses.append(f"{who}: newest state{'s' if len(rows) > 1 else ''} {ages} old")
        limit = f" (runtime.max_state_age_s = {self.max_state_age_s:g} s)" if any(
            r == "state_age" for r, _ in by_reason) else ""
        return events, Fault("not_following", f"robots {format_id_list(new)} not following{limit}: "
                                              f"{'; '.join(clauses)}; every robot stopped")

    def next_check(self, t: float, mask: np.ndarray, state_ages: np.ndarray) -> float:
        """When the first robot following at ``t`` [s] would stop following by its state's age
        alone (its newest state ``max_state_age_s`` old), a little after so that it is past it;
        inf if none follows."""
        following = ~mask
        if not following.any():
            return math.inf
        left = self.max_state_age_s - float(np.max(np.asarray(state_ages, float)[following]))
        return t + max(left, 0.0) + CHECK_SLACK_S


class LoopHealth:
    """Per robot and tick: state age and command lag (commands sent but not yet in ``cmd_seq``).

    A robot whose newest state is older than ``max_state_age_s`` at a tick is *stale* there; one
    stale or reporting another controller is *not following* (:func:`not_following`).
    Accumulates ``stale_ticks``, ``max_state_age_s`` and ``not_following_s`` (time spent not
    following, counted a period per such tick) per robot.
    """

    def __init__(self, robot_ids: Sequence[int], max_state_age_s: float, period_s: float) -> None:
        self.robot_ids = tuple(robot_ids)
        self.max_state_age_s = float(max_state_age_s)
        self.period_s = float(period_s)
        n = len(self.robot_ids)
        self.stale_ticks = np.zeros(n, np.int64)
        self.max_age = np.zeros(n)
        self.not_following_s = np.zeros(n)

    def update(self, state_ages: np.ndarray, foreign: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Take one tick's state ages (n,) [s] and which robots report another controller
        (``foreign``, (n,) bool); returns the stale robots and those not following, (n,) bool each."""
        ages = np.asarray(state_ages, float)
        stale = not_following(ages, None, self.max_state_age_s)
        astray = stale if foreign is None else stale | np.asarray(foreign, bool)
        self.stale_ticks += stale
        np.maximum(self.max_age, np.where(np.isfinite(ages), ages, 0.0), out=self.max_age)
        self.not_following_s += astray * self.period_s
        return stale, astray

    def summary(self, episodes: dict[int, int] | None = None) -> dict[str, dict[str, float]]:
        """``loop_health`` of the summary: per robot id ``{stale_ticks, max_state_age_s,
        not_following_s, not_following}`` (the last: its ``not_following`` events, ``episodes``)."""
        episodes = episodes or {}
        return {str(rid): {"stale_ticks": int(self.stale_ticks[k]), "max_state_age_s": float(self.max_age[k]),
                           "not_following_s": float(self.not_following_s[k]),
                           "not_following": int(episodes.get(rid, 0))}
                for k, rid in enumerate(self.robot_ids)}
