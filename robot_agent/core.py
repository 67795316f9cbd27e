"""The robot agent's logic: downlink -> firmware -> uplink, pure, with explicit time, for a
group of robots stepped together.

:class:`AgentCore` is shared by the real-time Zenoh process (``robot_agent.cli``) and the
virtual-time runner: it never reads a clock, never does I/O and never imports Zenoh. A shell
feeds it what arrives (:meth:`AgentCore.on_command`, :meth:`AgentCore.on_estop`), calls
:meth:`AgentCore.advance` with the current time and publishes what comes back (one payload per
robot key: the wire protocol is per robot), then sleeps until :meth:`AgentCore.next_event_time`.
One robot is a group of one; ``robot-agent --ids 1-250`` is one group, on one timer.

Event processing
----------------
Events are processed in time order; at equal times, in this order:

1. command deliveries (the downlinks' arrival times; FIFO among equal times),
2. watchdog deadlines (``last_cmd_t + watchdog_s`` of a robot that is not stopped),
3. the report cycle (``start_time + k * report_period_s`` per robot, k = 0, 1, ...),
4. publications of reports delayed by the uplinks (FIFO among equal times).

A delivery is bookkeeping: the firmware's verdict (executed, stale, duplicate, estopped)
depends only on sequence numbers and the e-stop, so it is decided at once, and an executed
command becomes a breakpoint of that robot's motion. The motion itself is integrated when it is
observed -- at a report, or at an e-stop -- for every robot due at that instant in one call of
:func:`emulator.firmware.integrate`, through the breakpoints in order. So results (odometry
noise draws included) do not depend on how often a shell calls ``advance``, nor on how robots
are grouped: the virtual-time runner and the real-time processes agree for the same arrival
times.

Each report cycle of a robot produces, at the report time ``tr``:

- one ``state`` report (per-robot ``seq`` +1, ``stamp = tr``) sent into its uplink: dropped,
  or published at each arrival time;
- one ``truth`` message (true pose, not delayed), published at ``tr``;
- one ``link`` batch (the robot's events since its previous batch, this report's uplink
  events included), published at ``tr`` when :data:`fleet.net.wire.LINK_BATCH_PERIOD_S` has passed since the
  robot's previous batch (a group's robots take turns: robot id i's first batch at its report
  i - 1, modulo the reports in a period, so a fleet's batches are spread over the period), when no
  command arrived since the previous report (the controller paused or ended its run), or when the
  events hold one that is not routine traffic (anything but :data:`ROUTINE_EVENTS`: a refusal, a
  watchdog stop, an e-stop), and otherwise kept for the next report. Link batches feed only the
  log and its accounting, so batching them costs no
  control: at 1,000 robots it takes 8,000 of the 30,000 messages a second off the controller.

Events (maps ``{t, event, seq, ...}`` in link batches; ``seq`` is the command's, or the state
report's for ``state_*``, -1 if unknown): ``rejected`` (payload not a valid command;
``reason``), ``dropped`` (lost on the downlink), ``delayed`` (scheduled; ``delay`` [s], one
per copy), ``delivered`` (reached the firmware), then ``foreign`` (another controller's: ``ctl``)
or ``executed`` / ``stale`` / ``duplicate`` / ``estopped`` (the firmware's verdict),
``watchdog`` (the watchdog stopped the robot), ``released`` (the robot obeys no controller any
more: ``ctl``, ``reason`` ``watchdog`` or ``gone``), ``estop``, ``state_dropped``,
``state_delayed`` (``delay`` [s]).

One controller at a time
------------------------
Each robot obeys one controller (:class:`ControlLatch`): the first command that reaches its
firmware latches the robot to that command's ``ctl`` (None, a command without the field, is one
anonymous controller), and every command of another ``ctl`` is then ``foreign``: counted, logged,
never executed, and it does not feed the watchdog. The latch is released when that controller's
liveliness token goes away (:meth:`AgentCore.on_controller_gone`: its commands still in flight
are foreign from then on, until its token comes back) or when the watchdog stops the robot. A
robot latched anew judges sequence numbers afresh (a new controller numbers from 1). Each state
reports the ``ctl`` its robot obeys (None while it obeys nobody). The decision is made where the
firmware judges a command (after the downlink), in :func:`judge`, which the ARCOS bridge shares.

E-stop
------
The e-stop does **not** pass through the link model: in the lab it is a separate safety
function (a hardware run-stop / dedicated channel), and a safety stop must not be subject to
emulated Wi-Fi loss. :meth:`AgentCore.on_estop` first processes every event due up to ``t``,
then latches every robot's e-stop at ``t`` and, the first time, sends one extra report at ``t``
(off the report grid, next ``seq``; the state still goes through the uplink) so the
controller and the log see ``stopped`` at once rather than up to one period later.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from itertools import repeat
from typing import Any

import numpy as np

from emulator import firmware as fw
from emulator.angles import wrap_angle
from emulator.firmware import FirmwareArrays, FirmwareParams, FirmwareState
from emulator.link import LinkGroup
from emulator.seeding import ODOMETRY, make_rng
from fleet.config import FleetConfig
from fleet.errors import ConfigError, WireError
from fleet.net import wire

__all__ = ["AgentCore", "COUNTERS", "LINK_BATCH_PERIOD_S", "ROUTINE_EVENTS", "ControlLatch", "judge", "build_core",
           "each_robot"]

#: Names of :meth:`AgentCore.counters`.
COUNTERS = (
    "received", "rejected", "dropped", "delivered", "executed", "stale", "duplicate",
    "estopped", "foreign", "released", "watchdog_stops", "reports_sent", "reports_dropped", "reports_published",
)
LINK_BATCH_PERIOD_S = wire.LINK_BATCH_PERIOD_S
#: Events that may wait for the next batch; any other goes out with the report it came before.
ROUTINE_EVENTS = frozenset({"delayed", "dropped", "delivered", "executed", "state_delayed", "state_dropped"})
_REASON_MAX = 120
#: dtypes of a pending change's (time, seq, v, w) (AgentCore._through_pending)
_CHANGE_DTYPES = (float, np.int64, float, float)
_INF = math.inf
#: The verdicts on a command copy, by code (:meth:`AgentCore._deliver_all`): the firmware's
#: (:data:`emulator.firmware.OUTCOMES`), then ``foreign``.
_VERDICTS = (*fw.OUTCOMES, "foreign")
_FOREIGN = len(fw.OUTCOMES)


class ControlLatch:
    """Which controller each of ``n`` robots obeys (see "One controller at a time" above).

    ``ctl`` (n,) object array: the obeyed controller's id, None when unlatched or anonymous;
    ``latched`` (n,) bool; ``gone``: controllers whose liveliness token went away (their late
    commands never latch a robot).
    """

    FOREIGN, SAME, NEW = 0, 1, 2

    def __init__(self, n: int) -> None:
        self.ctl = np.full(n, None, object)
        self.latched = np.zeros(n, bool)
        self.gone: set[str] = set()

    def admit(self, k: int, ctl: str | None) -> int:
        """A command of ``ctl`` at robot k: :attr:`FOREIGN`, :attr:`SAME` (the obeyed one) or
        :attr:`NEW` (the robot was free and now obeys ``ctl``)."""
        if self.latched[k]:
            return self.SAME if self.ctl[k] == ctl else self.FOREIGN
        if ctl is not None and ctl in self.gone:
            return self.FOREIGN
        self.latched[k] = True
        self.ctl[k] = ctl
        return self.NEW

    def release(self, rows: np.ndarray) -> list[tuple[int, str | None]]:
        """Free robots ``rows``; ``(row, ctl let go of)`` of those that were latched."""
        rows = np.asarray(rows, np.int64)
        held = rows[self.latched[rows]]
        out = list(zip(held.tolist(), self.ctl[held].tolist()))
        self.latched[held] = False
        self.ctl[held] = None
        return out

    def on_gone(self, ctl: str) -> list[tuple[int, str | None]]:
        """Controller ``ctl``'s token went away: free its robots (rows and ctl, as :meth:`release`)."""
        self.gone.add(ctl)
        return self.release(np.flatnonzero(self.latched & (self.ctl == ctl)))

    def on_alive(self, ctl: str) -> None:
        """Controller ``ctl``'s token is there (again): its commands may latch robots."""
        self.gone.discard(ctl)


def judge(latch: ControlLatch, k: int, estopped: bool, current_seq: int, cmd: wire.Command) -> tuple[str, int]:
    """The verdict on a command copy reaching robot k's firmware, and the seq it was judged against.

    ``foreign`` (another controller's: see :class:`ControlLatch`), else the firmware's
    (:func:`emulator.firmware.command_outcome`: ``estopped``, ``stale``, ``duplicate``,
    ``executed``), judged against ``current_seq``, or -1 when the robot has just latched to a new
    controller. An e-stopped robot latches to nobody."""
    if not estopped:
        admitted = latch.admit(k, cmd.ctl)
        if admitted == ControlLatch.FOREIGN:
            return "foreign", current_seq
        if admitted == ControlLatch.NEW:
            current_seq = -1
    return fw.command_outcome(estopped, current_seq, cmd.seq), current_seq


class AgentCore:
    """Emulated AmigoBots: Wi-Fi downlinks, ARCOS firmware, Wi-Fi uplinks, one row per robot.

    Parameters
    ----------
    fleet_id : str
        The fleet's id (Zenoh key prefix).
    robot_ids : sequence of int
        The robots of this group.
    initial_poses : (n, 3) array
        ``[x m, y m, theta rad]`` per robot, world frame, at its start time.
    firmware : FirmwareParams
        Firmware model parameters (one model for the group).
    downlink, uplink : LinkGroup
        Link models, one row per robot with its own generator (``NetworkParams.link_groups``).
    start_times : float or (n,) array
        Time of each robot's first report [s] (the shell's clock); its report grid starts there.
    odom_rngs : sequence of numpy.random.Generator, optional
        Odometry noise sources, one per robot; required if ``firmware`` has odometry noise
        (e.g. ``make_rng(seed, robot_id, ODOMETRY)``).
    """

    def __init__(self, fleet_id: str, robot_ids: Sequence[int], initial_poses: Any, firmware: FirmwareParams,
                 downlink: LinkGroup, uplink: LinkGroup, start_times: Any,
                 odom_rngs: Sequence[np.random.Generator] | None = None) -> None:
        self.fleet_id = fleet_id
        self.robot_ids = tuple(int(r) for r in robot_ids)
        n = len(self.robot_ids)
        if downlink.n != n or uplink.n != n:
            raise ValueError("one downlink and one uplink row per robot")
        if firmware.noisy and (odom_rngs is None or len(odom_rngs) != n):
            raise ValueError("the firmware has odometry noise: AgentCore needs odom_rngs, one per robot")
        self.index = {rid: k for k, rid in enumerate(self.robot_ids)}
        self.params = firmware
        self.downlink = downlink
        self.uplink = uplink
        self.start_times = np.broadcast_to(np.asarray(start_times, float), (n,)).copy()
        self._rngs = list(odom_rngs) if odom_rngs is not None else None
        self._fw = FirmwareArrays.at_rest(initial_poses, self.start_times)
        self._now = float(self.start_times.min())  # events are processed up to here
        # bookkeeping between integrations (the firmware's own view of each robot)
        self._cmd_seq = np.full(n, -1, np.int64)
        self._estopped = np.zeros(n, bool)
        self.latch = ControlLatch(n)
        self._deadline = self.start_times + firmware.watchdog_s
        self._first_deadline: float | None = None  # min of _deadline, None when it must be found again
        self._at_first = 0  # how many robots have that deadline
        self._pending: list[list[tuple[float, int, float, float]]] = [[] for _ in range(n)]
        # queues
        # (time, order, row, command or state), or (time, order, _MANY, (rows, items))
        self._deliveries: list[tuple[float, int, int, Any]] = []
        self._publications: list[tuple[float, int, int, Any]] = []
        self._order = 0  # FIFO tie-break for equal times
        self._report_k = np.zeros(n, np.int64)
        self._next_report = self.start_times.copy()
        self._first_report = float(self._next_report.min())
        self._state_seq = np.zeros(n, np.int64)
        # each robot's link events since its last batch, as (event, t, seq, delay) rows; the
        # fields beyond those of its few events that have any, by row index (wire.LinkRows)
        self._events: list[list[tuple[str, float, int, float | None]]] = [[] for _ in range(n)]
        self._extras: list[dict[int, dict[str, Any]] | None] = [None] * n
        # a robot whose pending events include one not in ROUTINE_EVENTS: its batch goes out at
        # its next report (set by _note, the one way such an event is added)
        self._notable = [False] * n
        # a routine batch goes out at a report from then on: robot id i's first at its report
        # (i - 1) modulo the reports in a batch period, so a fleet's batches are spread over the
        # period rather than all due at one report (at 100 robots, that burst on the agents made
        # every tenth controller tick twice as long); by id, so a robot's stream does not depend
        # on the group it is in
        slots = max(1, round(LINK_BATCH_PERIOD_S / firmware.report_period_s))
        turn = (np.array(self.robot_ids, np.int64) - 1) % slots
        self._link_due = self.start_times + turn * firmware.report_period_s
        self._received_at_report = np.zeros(n, np.int64)  # commands received up to the last report
        self._outbox: list[tuple[int, str, bytes, Any]] = []
        self._counts = {name: np.zeros(n, np.int64) for name in COUNTERS}
        self._keys = {rid: {leaf: wire.robot_key(fleet_id, rid, leaf) for leaf in (wire.STATE, wire.TRUTH, wire.LINK)}
                      for rid in self.robot_ids}
        self._truth_keys = [self._keys[rid][wire.TRUTH] for rid in self.robot_ids]
        self._state_keys = [self._keys[rid][wire.STATE] for rid in self.robot_ids]

    @property
    def n(self) -> int:
        return len(self.robot_ids)

    # ------------------------------------------------------------------ inputs

    def on_command(self, t: float, robot_id: int, payload: bytes) -> None:
        """A payload arrived on robot ``robot_id``'s ``cmd`` key at time ``t`` [s] (see
        :meth:`on_commands`)."""
        self.on_commands(t, [(robot_id, payload, None)])

    def on_commands(self, t: float, arrived: Sequence[tuple[int, bytes, wire.Command | None]]) -> None:
        """Payloads that arrived on ``cmd`` keys at time ``t`` [s]: ``(robot_id, payload,
        command)`` (``command``: the payload already decoded, from an in-process transport, or
        None), at most one per robot.

        Each is decoded (invalid: counted ``rejected``, event ``rejected``, nothing else
        happens), then passed through its robot's downlink: lost (``dropped``) or scheduled for
        delivery to the firmware at each arrival time (``delayed``); the downlinks of all of
        them are drawn in one call. Events due before ``t`` are processed first (their messages
        come with the next :meth:`advance`), so link batches stay in time order. A ``t``
        earlier than the time already processed is taken as that time.
        """
        t = max(float(t), self._now)
        if t > self._now:
            self._process(t)
        counts, index = self._counts, self.index
        received = [index[robot_id] for robot_id, _, _ in arrived]
        np.add.at(counts["received"], received, 1)
        cmds = [command for _, _, command in arrived]
        if None in cmds:  # payloads to decode (an in-process transport hands them decoded)
            rows, cmds = [], []
            decode = wire.decode_command
            for k, (_, payload, command) in zip(received, arrived):
                if command is None:
                    try:
                        command = decode(payload)
                    except WireError as exc:
                        counts["rejected"][k] += 1
                        self._note(k, "rejected", max(t, float(self.start_times[k])), -1,
                                   reason=str(exc)[:_REASON_MAX])
                        continue
                rows.append(k)
                cmds.append(command)
        else:
            rows = received
        if not rows:
            return
        idx = np.array(rows)
        sent = np.maximum(t, self.start_times[idx])  # a robot that has not started yet: at its start
        first, second = self.downlink.transmit_all(idx, sent)
        all_events, deliveries, push, order = self._events, self._deliveries, heapq.heappush, self._order
        # every copy landing at one instant, one each (a link that delays all alike): one queue entry
        together = (len(rows) > 1 and not np.count_nonzero(first != first[0]) and first[0] != _INF
                    and not np.count_nonzero(second != _INF))
        lost = []
        if together:  # (a perfect link) the loop below, without its tests
            arrival = float(first[0])
            for k, cmd, ts in zip(rows, cmds, sent.tolist()):
                all_events[k].append(("delayed", ts, cmd.seq, arrival - ts))
            push(deliveries, (arrival, order, _MANY, (rows, cmds)))
            order += 1
        else:
            for k, cmd, ts, a, b in zip(rows, cmds, sent.tolist(), first.tolist(), second.tolist()):
                events = all_events[k]
                if a == _INF:
                    lost.append(k)
                    events.append(("dropped", ts, cmd.seq, None))
                    continue
                for arrival in (a, b) if b != _INF else (a,):
                    events.append(("delayed", ts, cmd.seq, arrival - ts))
                    push(deliveries, (arrival, order, k, cmd))
                    order += 1
        self._order = order
        if lost:
            np.add.at(counts["dropped"], lost, 1)

    def on_estop(self, t: float) -> None:
        """E-stop at time ``t`` [s]: process events due up to ``t``, then stop and latch every
        robot of the group. Not through the link model (see the module docstring). Messages
        that became due are returned by the next :meth:`advance`."""
        t = max(float(t), self._now)
        self._process(t)
        rows = np.arange(self.n)
        self._integrate(rows, t)
        s = self._fw
        z = np.zeros(self.n)
        self._fw = s.replace(v=z, w=z.copy(), target_v=z.copy(), target_w=z.copy(), estopped=np.ones(self.n, bool))
        fresh = np.flatnonzero(~self._estopped)
        self._estopped[:] = True
        self._deadline[:] = _INF
        self._first_deadline, self._at_first = _INF, self.n
        for k in fresh.tolist():
            self._note(k, "estop", t, int(self._cmd_seq[k]))
        if fresh.size:
            self._report(fresh, t, on_grid=False)

    def on_controller_gone(self, t: float, ctl: str) -> None:
        """Controller ``ctl``'s liveliness token went away at ``t`` [s]: events due up to ``t``
        first, then its robots are released (``released`` events, reason ``gone``) and its
        commands still in flight are foreign."""
        t = max(float(t), self._now)
        self._process(t)
        for k, old in self.latch.on_gone(ctl):
            self._counts["released"][k] += 1
            self._note(k, "released", max(t, float(self.start_times[k])), int(self._cmd_seq[k]), ctl=old, reason="gone")

    def on_controller_alive(self, t: float, ctl: str) -> None:
        """Controller ``ctl``'s liveliness token is there at ``t`` [s] (again)."""
        self._process(max(float(t), self._now))
        self.latch.on_alive(ctl)

    # ------------------------------------------------------------------ time

    def advance(self, t: float, encode: bool = True) -> list[tuple[int, str, bytes | None, Any]]:
        """Process every event due up to ``t`` [s] and return what is to be published.

        Returns
        -------
        list of (robot_id, kind, payload, message)
            In order of publication time; ``kind`` is ``"state"``, ``"truth"`` or ``"link"``;
            ``message`` is the payload decoded (a ``wire.State``, ``wire.Truth`` or the link
            batch as a :class:`fleet.net.wire.LinkRows`, which reads like its map), for
            in-process consumers; ``payload`` the exact wire bytes
            (:func:`fleet.net.wire.encode_message`), or None with ``encode=False`` (an
            in-process transport encodes only what some consumer reads). With ``encode=False``
            the truths of one report instant come as one :class:`fleet.net.wire.TruthRows`
            (``robot_id`` None, kind :data:`fleet.net.wire.TRUTHS`) where the robots' link
            batches would follow their own truths, and states published at one instant as one
            :class:`fleet.net.wire.StateRows` (kind :data:`fleet.net.wire.STATES`).
        """
        self._process(max(float(t), self._now))
        out = self._outbox
        self._outbox = []
        if encode:
            encode_message = wire.encode_message
            out = [(rid, kind, encode_message(kind, msg), msg) for rid, kind, _, msg in each_robot(out)]
        return out

    def next_event_time(self) -> float:
        """Earliest time [s] at which :meth:`advance` has something to do."""
        if self._outbox:
            return self._now
        nxt = self._first_report
        if self._deliveries and self._deliveries[0][0] < nxt:
            nxt = self._deliveries[0][0]
        if self._publications and self._publications[0][0] < nxt:
            nxt = self._publications[0][0]
        wd = self._next_deadline()
        return wd if wd < nxt else nxt

    def _next_deadline(self) -> float:
        if self._first_deadline is None:
            deadline = self._deadline
            first = deadline.min()
            self._first_deadline, self._at_first = float(first), int(np.count_nonzero(deadline == first))
        return self._first_deadline

    def _set_deadline(self, k: int, value: float) -> None:
        # the earliest deadline and how many robots share it, kept as deadlines move: a group's
        # robots all commanded at one tick share one, and each delivery moves one robot's on, so
        # the minimum is searched again once the last of them moved (not at every delivery: at 250
        # robots those searches were a twentieth of the agent's time)
        old = self._deadline[k]
        self._deadline[k] = value
        first = self._first_deadline
        if first is not None:
            if value < first:
                self._first_deadline, self._at_first = value, 1
            elif value == first:
                if old != first:
                    self._at_first += 1
            elif old == first:
                self._at_first -= 1
                if self._at_first <= 0:
                    self._first_deadline = None  # the earliest moved: find it again when asked

    # ------------------------------------------------------------------ views

    def counters(self, robot_id: int) -> dict[str, int]:
        """Counts of one robot (a copy): ``received`` (cmd payloads), ``rejected`` (invalid),
        ``dropped`` (lost on the downlink), ``delivered`` (copies that reached the firmware),
        ``executed``, ``stale``, ``duplicate``, ``estopped`` (firmware verdicts), ``foreign``
        (another controller's), ``released`` (latches let go), ``watchdog_stops``,
        ``reports_sent`` (state reports the firmware produced), ``reports_dropped`` (lost on the
        uplink), ``reports_published`` (state payloads returned by :meth:`advance`, duplicates
        included)."""
        k = self.index[robot_id]
        return {name: int(a[k]) for name, a in self._counts.items()}

    def firmware_state(self, robot_id: int) -> FirmwareState:
        """Robot ``robot_id``'s firmware state at :attr:`now` (its motion integrated through the
        commands executed so far; reading it changes nothing)."""
        k = self.index[robot_id]
        row = np.array([k])
        part = self._through_pending(row, self._now, commit=False)
        return part.row(0)

    @property
    def now(self) -> float:
        """Time up to which events have been processed [s]."""
        return self._now

    # ------------------------------------------------------------------ internals

    def _process(self, t: float) -> None:
        deliveries, publications = self._deliveries, self._publications
        while True:
            td = deliveries[0][0] if deliveries else _INF
            tw = self._next_deadline()
            tr = self._first_report
            tp = publications[0][0] if publications else _INF
            if td <= tw and td <= tr and td <= tp:
                if td > t:
                    break
                _, _, k, cmd = heapq.heappop(deliveries)
                if k == _MANY or (deliveries and deliveries[0][0] == td):  # a tick's commands land together
                    ks, cmds = _taken(k, cmd, deliveries, td)
                    self._deliver_all(td, ks, cmds)
                else:
                    self._deliver(k, td, cmd)
            elif tw <= tr and tw <= tp:
                if tw > t:
                    break
                self._watchdog(tw)
            elif tr <= tp:
                if tr > t:
                    break
                self._report(np.flatnonzero(self._next_report == tr), tr)
            else:
                if tp > t:
                    break
                _, _, k, state = heapq.heappop(publications)
                if k == _MANY or (publications and publications[0][0] == tp):  # a report instant's states
                    self._publish_all(*_taken(k, state, publications, tp))
                else:
                    self._counts["reports_published"][k] += 1
                    self._outbox.append((self.robot_ids[k], wire.STATE, None, state))
        self._now = t

    def _publish_all(self, rows: list[int], states: list[wire.State]) -> None:
        """States published at one instant, in FIFO order, as one :class:`~fleet.net.wire.StateRows`
        (:meth:`advance`)."""
        np.add.at(self._counts["reports_published"], rows, 1)
        robot_ids, keys = self.robot_ids, self._state_keys
        self._outbox.append((None, wire.STATES, None, wire.StateRows([robot_ids[k] for k in rows],
                                                                     [keys[k] for k in rows], states)))

    def _deliver(self, k: int, td: float, cmd: wire.Command) -> None:
        """A command copy reaches robot k's firmware: its verdict now, its motion at the next
        integration (a breakpoint)."""
        if self._deadline[k] <= td:  # the watchdog expired at this very instant: it came first
            self._watchdog(float(self._deadline[k]))
        counts, events = self._counts, self._events[k]
        counts["delivered"][k] += 1
        events.append(("delivered", td, cmd.seq, None))
        outcome, self._cmd_seq[k] = judge(self.latch, k, bool(self._estopped[k]), int(self._cmd_seq[k]), cmd)
        counts[outcome][k] += 1
        if outcome == "foreign":
            self._note(k, outcome, td, cmd.seq, ctl=cmd.ctl)
            return
        if outcome in ROUTINE_EVENTS:
            events.append((outcome, td, cmd.seq, None))
        else:
            self._note(k, outcome, td, cmd.seq)
        if outcome == "executed":
            self._cmd_seq[k] = cmd.seq
            self._set_deadline(k, td + self.params.watchdog_s)
            self._pending[k].append((td, cmd.seq, cmd.v, cmd.w))

    def _deliver_all(self, td: float, rows_list: list[int], cmds: list[wire.Command]) -> None:
        """Command copies (``cmds[i]`` for row ``rows_list[i]``) reaching their robots' firmware
        at one instant, in FIFO order: what :meth:`_deliver` does for each in turn, decided for
        all of them at once. Copies for one robot twice, of more than one controller, or for a
        robot whose watchdog expires at this instant go through :meth:`_deliver` one by one
        (their verdicts depend on each other)."""
        ctl = cmds[0].ctl
        rows = np.array(rows_list, np.int64)
        if (len(set(rows_list)) < len(rows_list) or any(cmd.ctl != ctl for cmd in cmds)
                or np.count_nonzero(self._deadline[rows] <= td)):
            for k, cmd in zip(rows_list, cmds):
                self._deliver(k, td, cmd)
            return
        counts, latch = self._counts, self.latch
        counts["delivered"][rows] += 1
        seq = np.array([cmd.seq for cmd in cmds], np.int64)
        estopped = self._estopped[rows]
        # judge(), for every row: an e-stopped robot latches to nobody; a latched one obeys its
        # controller only; a free one latches to this one unless its token went away. (judge stays
        # plain Python for the copies that land alone -- every copy, on a jittered link: judging
        # those through these arrays made a compensated lossy virtual run 18 % slower. The two
        # agree: tests/test_agent_group.py runs each robot alone against its group.)
        latched = latch.latched[rows]
        same = np.array([c == ctl for c in latch.ctl[rows].tolist()], bool)
        refused = ctl is not None and ctl in latch.gone
        foreign = ~estopped & (~same if refused else latched & ~same)
        new = ~estopped & ~latched & (not refused)
        if np.count_nonzero(new):
            latch.latched[rows[new]] = True
            latch.ctl[rows[new]] = ctl
        current = self._cmd_seq[rows]
        current[new] = -1
        code = fw.command_outcomes(estopped, current, seq)
        code[foreign] = _FOREIGN
        executed = code == fw.EXECUTED
        self._cmd_seq[rows] = np.where(executed, seq, current)
        for c, name in enumerate(_VERDICTS):
            hit = code == c
            if np.count_nonzero(hit):
                counts[name][rows[hit]] += 1
        if np.count_nonzero(executed):
            self._set_deadlines(rows[executed], td + self.params.watchdog_s)
        events, pending, executed_code = self._events, self._pending, fw.EXECUTED
        for k, cmd, c in zip(rows_list, cmds, code.tolist()):
            seq_k = cmd.seq
            if c == executed_code:
                events[k].extend((("delivered", td, seq_k, None), ("executed", td, seq_k, None)))
                pending[k].append((td, seq_k, cmd.v, cmd.w))
                continue
            events[k].append(("delivered", td, seq_k, None))
            if c == _FOREIGN:
                self._note(k, "foreign", td, seq_k, ctl=cmd.ctl)
            else:
                self._note(k, _VERDICTS[c], td, seq_k)

    def _set_deadlines(self, rows: np.ndarray, value: float) -> None:
        """:meth:`_set_deadline` of every row of ``rows`` (distinct) to one ``value``, in one step."""
        old = self._deadline[rows]
        self._deadline[rows] = value
        first = self._first_deadline
        if first is None:
            return
        if value < first:
            self._first_deadline, self._at_first = value, int(rows.size)
        elif value == first:
            self._at_first += int(np.count_nonzero(old != first))
        else:
            self._at_first -= int(np.count_nonzero(old == first))
            if self._at_first <= 0:
                self._first_deadline = None

    def _note(self, k: int, name: str, t: float, seq: int, **extra: Any) -> None:
        """Add an event outside ROUTINE_EVENTS to robot k's batch (``extra``: its fields beyond
        ``t``, ``event`` and ``seq``): the batch is due at its next report."""
        events = self._events[k]
        if extra:
            extras = self._extras[k]
            if extras is None:
                extras = self._extras[k] = {}
            extras[len(events)] = extra
        events.append((name, t, seq, None))
        self._notable[k] = True

    def _watchdog(self, tw: float) -> None:
        """Robots whose watchdog expires at ``tw``: stopped (their integration stops them there)
        and released by their controller's latch."""
        rows = np.flatnonzero(self._deadline == tw)
        for k in rows.tolist():
            self._set_deadline(k, _INF)
            self._counts["watchdog_stops"][k] += 1
            self._note(k, "watchdog", tw, int(self._cmd_seq[k]))
        for k, old in self.latch.release(rows):
            self._counts["released"][k] += 1
            self._note(k, "released", tw, int(self._cmd_seq[k]), ctl=old, reason="watchdog")

    def _through_pending(self, rows: np.ndarray, t: float, commit: bool) -> FirmwareArrays:
        """Rows ``rows`` integrated to ``t`` through their executed commands."""
        pending = [self._pending[k] for k in rows.tolist()]
        counts = [len(p) for p in pending]
        width = max(counts, default=0)
        if width == 1 and min(counts) == 1:  # one change each (a tick's command): one column
            columns = zip(*[changes[0] for changes in pending])
            ct, cs, cv, cw = (np.array(c, dtype)[:, None] for c, dtype in zip(columns, _CHANGE_DTYPES))
        else:
            shape = (rows.size, width)
            ct, cs = np.full(shape, _INF), np.zeros(shape, np.int64)
            cv, cw = np.zeros(shape), np.zeros(shape)
            if width:  # every row's changes into its row, left-aligned, in one assignment per column
                flat = [change for changes in pending for change in changes]
                row = np.repeat(np.arange(rows.size), counts)
                col = np.arange(row.size) - np.repeat(np.cumsum(counts) - counts, counts)
                ct[row, col] = [c[0] for c in flat]
                cs[row, col] = [c[1] for c in flat]
                cv[row, col] = [c[2] for c in flat]
                cw[row, col] = [c[3] for c in flat]
        rngs = None if self._rngs is None else [self._rngs[k] for k in rows.tolist()]
        if not commit and rngs is not None:  # a look that must not consume the noise streams
            rngs = [np.random.Generator(type(g.bit_generator)()) for g in rngs]
            for g, src in zip(rngs, (self._rngs[k] for k in rows.tolist())):
                g.bit_generator.state = src.bit_generator.state
        return fw.integrate(self.params, self._rows_of(rows), ct, cs, cv, cw, t, rngs)

    def _rows_of(self, rows: np.ndarray) -> FirmwareArrays:
        """The firmware arrays of ``rows`` (sorted, distinct: every index array here is): the
        arrays themselves when they are every row, as when a whole group reports at once (they
        are never changed in place, only replaced)."""
        return self._fw if rows.size == self.n else self._fw.take(rows)

    def _integrate(self, rows: np.ndarray, t: float) -> None:
        part = self._through_pending(rows, t, commit=True)
        self._fw = part if rows.size == self.n else self._fw.put(rows, part)
        for k in rows.tolist():
            self._pending[k] = []

    def _report(self, rows: np.ndarray, tr: float, on_grid: bool = True) -> None:
        """One report of each robot of ``rows`` at ``tr``: state into its uplink, truth and
        link batch out at once."""
        self._integrate(rows, tr)
        s = self._rows_of(rows)
        counts = self._counts
        counts["reports_sent"][rows] += 1
        seqs = self._state_seq[rows].tolist()
        self._state_seq[rows] += 1
        first, second = self.uplink.transmit_all(rows, tr)
        stopped = (s.stopped | s.estopped).tolist()
        ox, oy, oth = s.ox.tolist(), s.oy.tolist(), wrap_angle(s.otheta).tolist()
        v, w, cmd_seq = s.v.tolist(), s.w.tolist(), s.cmd_seq.tolist()
        ctls = self.latch.ctl[rows].tolist()
        received = counts["received"][rows]
        # due: the period passed, or no command came since the last report (the controller
        # paused or ended its run: the log must get the fate of its last commands now)
        link_due = ((self._link_due[rows] <= tr) | (received == self._received_at_report[rows])).tolist()
        self._received_at_report[rows] = received
        notable, all_events, robot_ids = self._notable, self._events, self.robot_ids
        publications, push, order, out = self._publications, heapq.heappush, self._order, self._outbox.append
        row_list, keys = rows.tolist(), self._truth_keys
        # the truths first, each robot's link batch after its truth (as one by one)
        out((None, wire.TRUTHS, None, wire.TruthRows([robot_ids[k] for k in row_list], [keys[k] for k in row_list], tr,
                                                      s.x, s.y, wrap_angle(s.theta), s.v, s.w)))
        state_of, link_kind, link_rows, extras = wire.State, wire.LINK, wire.LinkRows, self._extras
        dropped, batched = [], []  # rows whose report the uplink lost; rows whose batch went out
        # every report published at one instant, one copy each: one queue entry (see on_commands)
        together = (len(row_list) > 1 and not np.count_nonzero(first != first[0]) and first[0] != _INF
                    and not np.count_nonzero(second != _INF))
        if together:  # (a perfect link) what the loop below does, a column at a time
            arrival = float(first[0])
            delay = arrival - tr
            states = list(map(state_of, seqs, repeat(tr), ox, oy, oth, v, w, cmd_seq, stopped, ctls))
            for k, seq in zip(row_list, seqs):
                all_events[k].append(("state_delayed", tr, seq, delay))
            push(publications, (arrival, order, _MANY, (row_list, states)))
            order += 1
            due_rows = [k for k, due in zip(row_list, link_due) if due or notable[k]]
        else:
            due_rows = []
            for k, seq, a, b, sx, sy, sth, sv, sw, cs, stop, ctl, due in zip(
                    row_list, seqs, first.tolist(), second.tolist(), ox, oy, oth, v, w, cmd_seq, stopped, ctls, link_due):
                state = state_of(seq, tr, sx, sy, sth, sv, sw, cs, stop, ctl)
                events = all_events[k]
                if a == _INF and b == _INF:
                    dropped.append(k)
                    events.append(("state_dropped", tr, seq, None))
                else:
                    for arrival in (a, b):
                        if arrival != _INF:
                            events.append(("state_delayed", tr, seq, arrival - tr))
                            push(publications, (arrival, order, k, state))
                            order += 1
                if due or notable[k]:
                    due_rows.append(k)
        for k in due_rows:  # each robot's link batch after its truth, in row order (as one by one)
            rid = robot_ids[k]
            out((rid, link_kind, None, link_rows(rid, tr, all_events[k], extras[k])))
            all_events[k] = []
            extras[k] = None
            notable[k] = False
            batched.append(k)
        self._order = order
        if dropped:
            counts["reports_dropped"][dropped] += 1
        if batched:
            self._link_due[batched] = tr + LINK_BATCH_PERIOD_S
        if on_grid:
            self._report_k[rows] += 1
            self._next_report[rows] = self.start_times[rows] + self._report_k[rows] * self.params.report_period_s
            self._first_report = float(self._next_report.min())


#: The row of a queue entry that holds several rows' items at one time: ``(rows, items)``, in
#: FIFO order (one place in the queue's order: every entry after it comes after all of them).
_MANY = -1


def _taken(k: int, item: Any, queue: list, t: float) -> tuple[list[int], list[Any]]:
    """Every row and item due at ``t`` in ``queue``, in FIFO order, the first entry (row ``k``,
    ``item``) popped already."""
    if k == _MANY:
        rows, items = list(item[0]), list(item[1])
    else:
        rows, items = [k], [item]
    pop = heapq.heappop
    while queue and queue[0][0] == t:
        _, _, k, item = pop(queue)
        if k == _MANY:
            rows.extend(item[0])
            items.extend(item[1])
        else:
            rows.append(k)
            items.append(item)
    return rows, items


def each_robot(outputs: list[tuple[int | None, str, bytes | None, Any]]) -> list[tuple[int, str, bytes | None, Any]]:
    """``outputs`` with each rows message (:class:`~fleet.net.wire.TruthRows`,
    :class:`~fleet.net.wire.StateRows`) as its robots' own messages, in place."""
    rows_of = wire.ROWS_OF
    if not any(kind in rows_of for _, kind, _, _ in outputs):
        return outputs
    each = []
    for item in outputs:
        single = rows_of.get(item[1])
        if single is not None:
            each.extend((rid, single, None, message) for rid, _, message in item[3].messages())
        else:
            each.append(item)
    return each


def build_core(config: FleetConfig, robot_ids: Sequence[int], start_times: Any) -> AgentCore:
    """The agent logic for robots ``robot_ids`` of ``config``, starting at ``start_times`` [s]
    (one time for the group, or one per robot).

    Raises
    ------
    ConfigError
        A robot id is not in the configuration.
    """
    ids = [int(r) for r in robot_ids]
    unknown = [rid for rid in ids if rid not in config.robot_ids]
    if unknown:
        known = ", ".join(str(i) for i in config.robot_ids)
        raise ConfigError("--id", f"no robot with this id in the configuration (ids: {known})", unknown[0])
    downlink, uplink = config.network.link_groups(ids)
    odom = [make_rng(config.network.seed, rid, ODOMETRY) for rid in ids] if config.robot_model.noisy else None
    poses = np.array([config.robot(rid).pose for rid in ids], float)
    return AgentCore(config.fleet_id, ids, poses, config.robot_model, downlink, uplink, start_times, odom)
