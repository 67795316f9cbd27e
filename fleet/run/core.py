"""The controller on the wire, shared by every sampled runner (virtual time, real time).

:class:`ControllerCore` wraps :class:`fleet.control.formation.FormationController` (the law and
the robot's limits): it keeps the newest state of every robot from raw payloads, numbers the
commands and encodes them. The real-time Zenoh shell and the virtual-time runner both drive a
ControllerCore with explicit times, so they cannot differ.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from itertools import repeat

import numpy as np

from emulator.angles import wrap_angle
from emulator.firmware import FirmwareArrays
from fleet.control.compensation import (
    CommandHistory,
    CompensationInfo,
    DelayEstimators,
    firmware_arrays_of,
    predict_all,
    predictor_params,
)
from fleet.control.formation import ControlOutput, ControlSetup, FormationController
from fleet.control.safety import safety_scale
from fleet.errors import WireError
from fleet.net import wire

__all__ = ["ControllerCore", "RobotLink"]


@dataclass
class RobotLink:
    """What the controller knows of one robot's link: newest state and counters."""

    robot_id: int
    state: wire.State | None = None
    states_received: int = 0
    states_rejected: int = 0
    states_stale: int = 0


class ControllerCore:
    """The controller on the wire, with explicit time; no I/O.

    ``on_state(t, robot_id, payload)`` takes a raw state payload received at t;
    ``tick(t)`` computes and encodes one command per robot. Controller time
    for the law is ``t - t0`` where t0 is given to :meth:`start`.

    ``ctl`` is this controller's id (its Zenoh session id in real time): stamped on every command,
    and compared with the ``ctl`` each state reports (:meth:`foreign`: the robot obeys another
    controller). None: anonymous commands, as the original protocol's.

    With ``controller.latency_compensation`` on, the law runs on the poses predicted for the
    time the command lands (:mod:`fleet.control.compensation`); with ``controller.safety`` on, the
    safety layer scales the commands of robots driving an edge into its bound
    (:mod:`fleet.control.safety`). Both are off by default.
    """

    #: Commands kept per robot for the latency compensation (a ring of the last ones sent: 12.8 s
    #: at 10 Hz, beyond the 5 s prediction horizon and any report still worth predicting from).
    KEEP_COMMANDS = 128

    def __init__(self, setup: ControlSetup, law: str | None = None, ctl: str | None = None) -> None:
        self.setup = setup
        self.ctl = ctl
        self.robot_ids = setup.robot_ids
        self.n = setup.n
        self.law_name = law or setup.controller.law
        self.links = {rid: RobotLink(rid) for rid in setup.robot_ids}
        self.index = {rid: k for k, rid in enumerate(setup.robot_ids)}
        # per robot, in config order: newest reported pose, when it came, the command it reflects,
        # and the last command sent (arrays, so a tick reads them without a loop over robots)
        self._poses = np.array(setup.initial_poses, float)
        self._received_at = np.full(self.n, -np.inf)
        self._reflected = np.full(self.n, -1, np.int64)
        self._seq = np.zeros(self.n, np.int64)
        #: robots whose newest state names another controller, and whom (robot id -> its ctl)
        self._foreign = np.zeros(self.n, bool)
        self.foreign_ctl: dict[int, str] = {}
        self.controller: FormationController | None = None
        self.t0 = 0.0
        self.compensation = setup.controller.latency_compensation
        self.safety = setup.controller.safety
        #: with latency compensation: the commands sent, each robot's newest report as arrays
        #: (stamp, x, y, theta, v, w; stopped) and the delay estimators of every robot
        self.history: CommandHistory | None = None
        self.estimators: DelayEstimators | None = None
        if self.compensation.enabled:
            self._model = predictor_params(setup.robot_model)
            self.history = CommandHistory(self.n, self.KEEP_COMMANDS)
            self.estimators = DelayEstimators(self.n, setup.robot_model, self.compensation)
            self._reports = np.zeros((self.n, 6))
            self._stopped = np.zeros(self.n, bool)
            self._has_state = np.zeros(self.n, bool)
        #: the prediction for one tick time, made ahead (:meth:`prepare`): (t, end, lost, moved),
        #: and the rows still valid in it (a robot's new state makes its row stale; a command
        #: sent, all rows)
        self._ahead: tuple | None = None
        self._fresh = np.zeros(self.n, bool)

    # -- inputs
    def on_state(self, t: float, robot_id: int, payload: bytes, state: wire.State | None = None) -> bool:
        """Accept the newest state of a robot; reject malformed or older ones (counted).

        ``state`` is the payload already decoded, when the transport has it (in process)."""
        link = self.links.get(robot_id)
        if link is None:
            return False
        if state is None:
            try:
                state = wire.decode_state(payload)
            except WireError:
                link.states_rejected += 1
                return False
        k = self._accept(link, robot_id, state)
        if k is None:
            return False
        self._poses[k] = (state.x, state.y, state.theta)
        self._received_at[k] = t
        self._reflected[k] = state.cmd_seq
        if self.estimators is not None:
            self._reports[k] = (state.stamp, state.x, state.y, state.theta, state.v, state.w)
            self._stopped[k] = state.stopped
            self._has_state[k] = True
            self.estimators.on_state(k, t, state, self.history)
            self._fresh[k] = False  # its report and its uplink estimate changed
        return True

    def on_states(self, t: float, robot_ids: list[int], states: list[wire.State]) -> list[int]:
        """:meth:`on_state` of decoded states received together at ``t`` (an in-process
        transport's rows), each robot once at most; returns the robots whose state was taken.
        The checks run state by state, the arrays are written once for all of them."""
        if self.estimators is not None or len(set(robot_ids)) < len(robot_ids):
            return [rid for rid, st in zip(robot_ids, states) if self.on_state(t, rid, b"", st)]
        links, accept = self.links, self._accept
        taken, rows, newest = [], [], []
        for rid, state in zip(robot_ids, states):
            link = links.get(rid)
            if link is None:
                continue
            k = accept(link, rid, state)
            if k is None:
                continue
            taken.append(rid)
            rows.append(k)
            newest.append(state)
        if rows:
            self._poses[rows] = [(st.x, st.y, st.theta) for st in newest]
            self._received_at[rows] = t
            self._reflected[rows] = [st.cmd_seq for st in newest]
        return taken

    def _accept(self, link: RobotLink, robot_id: int, state: wire.State) -> int | None:
        """A decoded state on its robot's link: stale (not newer than the newest: counted), None;
        else taken as the newest, the robot marked foreign while it names another controller,
        and its index returned (the caller writes its arrays)."""
        if link.state is not None and state.seq <= link.state.seq:
            link.states_stale += 1
            return None
        link.state = state
        link.states_received += 1
        k = self.index[robot_id]
        other = state.ctl
        if other is not None and other != self.ctl:
            self._foreign[k] = True
            self.foreign_ctl[robot_id] = other
        elif robot_id in self.foreign_ctl:  # (foreign_ctl holds exactly the robots marked in _foreign)
            self._foreign[k] = False
            del self.foreign_ctl[robot_id]
        return k

    def poses(self) -> np.ndarray:
        """(n, 3) newest reported poses, in config order (config pose where none yet)."""
        return self._poses.copy()

    def start(self, t0: float) -> None:
        """Fix t = 0 of the run and the edge bounds from the newest poses."""
        self.t0 = t0
        self.controller = FormationController(self.setup, self.law_name, self.poses())

    # -- outputs
    def tick(self, t: float) -> tuple[ControlOutput, list[tuple[int, bytes]]]:
        """One control step at time t: the control output and one encoded command per robot."""
        out = self.control(t)
        return out, self.encode(t, out)

    def control(self, t: float, weights=None, scheduled: float | None = None) -> ControlOutput:
        """The control output at time t from the newest poses (the first half of :meth:`tick`);
        ``weights``: each edge's pull on its robots (:class:`fleet.control.laws.EdgeWeights`), None:
        fully (a robot lost or not following pulls no neighbour:
        :meth:`fleet.run.protocol.FleetMonitor.edge_weights`). ``scheduled``: the tick's scheduled
        time, which the compensation predicts for (as :meth:`prepare` did; default t)."""
        if self.controller is None:
            self.start(t)
        if self.compensation.enabled:
            info = self.predict(t, t if scheduled is None else scheduled)
            out = replace(self.controller.compute(info.t_law, info.predicted, weights), compensation=info)
            poses = info.predicted
        else:
            poses = self.poses()
            out = self.controller.compute(t - self.t0, poses, weights)
        if self.safety.enabled:
            out = self._guard(out, poses)
        return out

    @property
    def prepares(self) -> bool:
        """Whether :meth:`prepare` does anything (the latency compensation is on)."""
        return self.estimators is not None

    def prepare(self, t: float) -> None:
        """Predict every robot for the tick at time t now, ahead of it, from the states in so
        far (a real-time loop calls this a few ms before the tick): the tick then replays only
        the robots whose state came since. Rows are independent (the firmware replay computes
        each row as a robot of its own), so the tick's prediction is the same as one made at
        the tick. Nothing to do without compensation."""
        if self.estimators is not None:
            self._predicted(t)

    def predict(self, t: float, scheduled: float | None = None) -> CompensationInfo:
        """Poses predicted for the time a command sent at the tick lands (see
        :mod:`fleet.control.compensation`): ``scheduled`` (default t) + the downlink delay; every
        robot in one firmware replay, or the rows not :meth:`prepare`-d; a robot without a state
        keeps its configured pose. The law is evaluated at controller time t + rtt / 2."""
        scheduled = t if scheduled is None else scheduled
        reported = self.poses()
        est = self.estimators
        down, up = est.downlink_s(), est.uplink_s()
        end, lost, moved = self._predicted(scheduled)
        stamps = self._reports[:, 0]
        predicted = reported.copy()
        predicted[moved] = np.stack((end.x, end.y, wrap_angle(end.theta)), axis=1)[moved]
        horizon = np.where(moved, end.t - stamps, 0.0)
        lost = np.where(moved, lost, 0)
        t_law = t - self.t0 + 0.5 * float(np.mean(down + up))
        return CompensationInfo(reported, predicted, horizon, down, up, lost.astype(int), t_law)

    def _predicted(self, t: float) -> tuple[FirmwareArrays, np.ndarray, np.ndarray]:
        """(end, lost, moved) of every robot for a tick at time t: the rows made ahead for the
        same t and still fresh kept, the others replayed."""
        ahead = self._ahead
        if ahead is not None and ahead[0] == t:
            _, end, lost, moved = ahead
            rows = np.flatnonzero(~self._fresh)
            if rows.size:
                part, part_lost, part_moved = self._replay(t, rows)
                end = end.put(rows, part)
                lost, moved = lost.copy(), moved.copy()
                lost[rows], moved[rows] = part_lost, part_moved
        else:
            end, lost, moved = self._replay(t, None)
        self._ahead = (t, end, lost, moved)
        self._fresh[:] = True
        return end, lost, moved

    def _replay(self, t: float, rows: np.ndarray | None) -> tuple[FirmwareArrays, np.ndarray, np.ndarray]:
        """The firmware replay of ``rows`` (None: every robot) to time t + downlink delay."""
        est, history = self.estimators, self.history
        down, lost_tol = est.downlink_s(), est.lost_tol_s()
        reflected, reports, stopped, has = self._reflected, self._reports, self._stopped, self._has_state
        pending = history.pending(reflected)
        cols = np.arange(self.n)
        if rows is not None:
            reflected, reports, stopped, has = reflected[rows], reports[rows], stopped[rows], has[rows]
            pending = tuple(a[rows] for a in pending)
            down, lost_tol, cols = down[rows], lost_tol[rows], cols[rows]
        slot = np.maximum(reflected, 0) % history.keep
        exec_known = (reflected >= 0) & (history.seq[slot, cols] == reflected)
        start = firmware_arrays_of(reports, reflected, stopped, history.v[slot, cols], history.w[slot, cols],
                                   exec_known, self._model)
        stamps = reports[:, 0]
        h = np.where(has, np.minimum(t + down, stamps + self.compensation.max_horizon_s), stamps)
        end, lost, moved = predict_all(self._model, start, pending, down, h, lost_tol)
        return end, lost, moved & has

    def after_tick(self) -> None:
        """Work that can wait until the tick's commands are out: the delay estimators fit the
        report pairs received so far, in batches (:meth:`DelayEstimators.due`; their samples
        enter the next ticks' estimates)."""
        if self.estimators is not None and self.estimators.due():
            self._ahead = None  # new delay samples: every robot's estimate may have moved

    def _guard(self, out: ControlOutput, poses: np.ndarray) -> ControlOutput:
        ctl = self.controller
        edge_margin, _ = ctl.margins(out.t, out.law)
        info = safety_scale(self.safety, ctl.graph.edges, poses, out.v, out.law.z, edge_margin)
        if not info.active:
            return replace(out, safety=info)
        return replace(out, v=out.v * info.scale, safety=info)

    def encode(self, stamp: float, out: ControlOutput) -> list[tuple[int, bytes, wire.Command]]:
        """One numbered command per robot from ``out``, stamped ``stamp`` (the send time) [s]:
        ``(robot_id, payload, command)``.

        The real-time shell stamps after computing, so the stamp is the send time and a
        latency measured from it is the transport's, not the law's.
        """
        return self._encode(stamp, out.v, out.w)

    def stop_commands(self, t: float) -> list[tuple[int, bytes, wire.Command]]:
        """Zero-velocity commands for every robot (end of run, faults)."""
        zeros = np.zeros(self.n)
        return self._encode(t, zeros, zeros)

    def _encode(self, t: float, v: np.ndarray, w: np.ndarray) -> list[tuple[int, bytes, wire.Command]]:
        self._seq += 1
        self._ahead = None  # every robot has a command more pending
        v, w = np.asarray(v, float), np.asarray(w, float)
        if self.history is not None:  # kept for the latency compensation (a ring: old ones drop out)
            self.history.record(self._seq, t, v, w)
        payloads = wire.encode_commands(self._seq, t, v, w, self.ctl)  # one array, not n msgpack calls
        commands = map(wire.Command, self._seq.tolist(), repeat(t), v.tolist(), w.tolist(), repeat(self.ctl))
        return list(zip(self.robot_ids, payloads, commands))

    def rejoin(self, robot_id: int) -> None:
        """A restarted agent numbers its reports from 0 again: take its next report whatever its seq."""
        link = self.links[robot_id]
        if link.state is not None:
            link.state = link.state._replace(seq=-1)

    def command_lag(self) -> np.ndarray:
        """(n,) commands sent to each robot that its newest state does not reflect yet."""
        return self._seq - np.maximum(self._reflected, 0)

    def foreign(self) -> np.ndarray:
        """(n,) bool: the robot's newest state reports another controller than this one (a
        state without ``ctl``, or with None, reports none)."""
        return self._foreign.copy()

    def state_ages(self, t: float) -> np.ndarray:
        """(n,) time since each robot's newest state was received [s] (inf before the first)."""
        return t - self._received_at

    def state_age(self, robot_id: int, t: float) -> float:
        """Time since robot ``robot_id``'s newest state was received [s]."""
        return float(t - self._received_at[self.index[robot_id]])
