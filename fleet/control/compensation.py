"""Latency compensation: the paper's law on the pose each robot will have when the command lands.

Off by default (``controller.latency_compensation.enabled``), so the published law runs as
written. When on, :class:`~fleet.run.core.ControllerCore` keeps the commands it sent (a
:class:`CommandHistory`: seq, send time, v, w per robot) and the :class:`DelayEstimators` of
every robot; at every tick :func:`predict_all` propagates each robot's newest report through
the commands not yet reflected in it with the firmware model, up to the time the new command
will take effect, and the law is computed on those predicted poses.

Everything is vectorised over robots: one firmware replay (``emulator.firmware.integrate``) of
all robots predicts a tick, and one replay per search round of all report pairs x candidate
delays fits the delay samples (:meth:`DelayEstimators.solve`, run after the tick's commands are
out, so the fit never delays a command; its samples enter the next tick's estimates).

Clocks
------
No clock synchronisation is assumed. Controller times (send ``ts_k`` of command k, receive
``tr`` of a state) are on the controller's clock; a state's ``stamp`` is on the agent's. With
an unknown offset ``c`` (agent clock = controller clock - c) and true one-way delays ``D_d``,
``D_u``, what the stamps and sequence numbers observe is

* ``delta = D_d - c``: a command sent at ``ts`` lands at agent time ``ts + delta``;
* ``up = D_u + c``: a report stamped ``s`` is received at ``s + up``;

and their sum, the round trip ``D_d + D_u``, is offset-free. The predictor needs exactly
``delta`` (it works in agent time from the report's stamp), so the offset never has to be
known. On one host, or with synchronised clocks (c = 0, as in the virtual-time runner),
``delta`` and ``up`` are the true one-way delays.

The delay estimator
-------------------
*Round trips through cmd_seq.* Let report ``s`` be the first whose ``cmd_seq`` reached
``c_s`` and ``p`` the report received before it (``cmd_seq`` below ``c_s``). Command ``c_s``
then landed in ``(p.stamp, s.stamp]`` (agent time), so ``delta`` lies in
``(p.stamp - ts_c, s.stamp - ts_c]`` -- the round trip ``tr - ts_c`` minus a report-phase
wait in ``[0, report period)``. That bound is 100 ms wide at the AmigoBot's 10 Hz report
cycle and, with the controller's ticks phase-locked to the report cycle, the same interval
every time, so averaging does not narrow it.

*The report as a stopwatch.* The report also carries the velocities actually executed and
the (odometric) pose, and the firmware ramps the velocities toward each new command at known
accelerations: how far the ramp, and the motion, got by ``s.stamp`` says when the command
landed. For a window with exactly one new command (``c_s = p.cmd_seq + 1``; with jitter two
commands in one window cannot be told apart) and a candidate ``delta`` in the interval, the
firmware model is run from report ``p`` (its pose and v, w; targets of the command it was
executing) with command ``c_s`` landing at ``ts_c + delta``, to ``s.stamp``; the residual is
the mismatch with report ``s`` in standard deviations (``velocity_resolution`` for v and w,
``pose_resolution`` for the pose; the pose is left out when the robot model has odometry
noise). The minimiser (a 13-point grid, then parabolic steps on a shrinking stencil around the
best point, to nanoseconds) is one delay sample when the fit is
consistent (residual below ``fit_sigma``) and sharp (one more standard deviation of residual
within ``sharp_ms`` on each side that is not an interval end); a command that changes nothing
the report can see (a robot at rest told to stay at rest) gives no sample. ``delta`` is the
median of the last ``window`` samples; their spread (1.4826 MAD) sets how late a command may
be before it is taken as lost. Against the link model's own delays, single samples are exact
(to microseconds) on the AmigoBot, and the median is within a few ms of the mean delay of a
50 +- 10 ms link (tests/test_compensation.py).

*A large fleet* fits each robot's pairs at most every ``n / MAX_PAIRS_PER_S`` seconds
(:attr:`DelayEstimators.MAX_PAIRS_PER_S`, 500 fits a second for the fleet): below 50 robots every
pair is fitted, as above; at 100 robots every other one.

*Uplink.* ``up`` is the median of ``tr - stamp`` over the last ``window`` reports. Before the
first downlink sample ``delta`` is ``initial_downlink_ms`` if given, else ``up`` (symmetric
link, shared clock).

Prediction
----------
From the newest report (agent time ``stamp``) the firmware state is rebuilt (pose, executed
v and w, targets of the command ``cmd_seq`` clamped to the limits; stopped means targets 0).
Each command ``j > cmd_seq`` sent so far lands at ``ts_j + delta``: one that should have
landed more than ``lost_tol`` before the report's stamp but is not reflected in it is taken
as lost (the robot keeps executing the previous command, as it does); one due at or just
before the stamp lands at the stamp. The firmware (limits and ramps, no watchdog) runs to the
horizon ``H = now + delta`` (agent time), when the command being computed lands, capped at
``max_horizon_s`` after the stamp. The law is evaluated at controller time ``now + rtt / 2``.

At zero delay (a report stamped at the tick, received at once) ``delta`` and ``up`` are
exactly 0, ``H`` is the report's stamp, nothing is propagated and the law sees the reported
poses at the tick time: compensation is then the identity, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import numpy as np

from emulator import firmware as fw
from emulator.firmware import FirmwareArrays, FirmwareParams, FirmwareState
from fleet.errors import ConfigError, check_keys
from fleet.net import wire

__all__ = [
    "CompensationParams",
    "SentCommand",
    "CommandHistory",
    "DelayEstimators",
    "CompensationInfo",
    "firmware_state_of",
    "firmware_arrays_of",
    "predict_all",
    "predict_state",
    "parse_compensation",
    "compensation_overrides",
    "COMPENSATED",
]

#: Name of the compensated variant of the paper's law (the ``law`` column of fleet-stress).
COMPENSATED = "fixed_time_ppc+compensation"

_MAD_TO_STD = 1.4826
_GRID = 13  # candidate delays per interval before refinement
_REFINE = 28  # golden-section steps (interval / 12 * 0.618^28: well below a microsecond)


@dataclass(frozen=True)
class CompensationParams:
    """``controller.latency_compensation``.

    Attributes
    ----------
    enabled : bool
        Compensate (default False: the paper's law as published).
    window : int
        Delay samples kept for the medians (>= 1).
    max_horizon_s : float
        Longest prediction from a report's stamp [s], > 0.
    initial_downlink_ms : float or None
        Downlink delay assumed before the first sample [ms]; None: the uplink estimate.
    fixed_downlink_ms : float or None
        Skip the downlink estimator and use this delay [ms] (a known link, or a test).
    min_lost_tol_ms : float
        Smallest lateness [ms] after which an unreflected command is taken as lost, >= 0;
        the tolerance is ``max(min_lost_tol_ms, 4 * spread)``.
    velocity_resolution : float
        Standard deviation taken for the reported v [m/s] and w [rad/s], > 0.
    pose_resolution : float or None
        Standard deviation taken for the reported x, y [m] and theta [rad], > 0; None (or a
        robot model with odometry noise) leaves the pose out of the fit.
    sharp_ms : float
        A sample counts only if the delays fitting within one standard deviation span less
        than this on each side of the best fit [ms], > 0.
    fit_sigma : float
        ... and if the best fit's residual is below this many standard deviations, > 0.
    path : str
        Configuration path, for error messages.
    """

    enabled: bool = False
    window: int = 31
    max_horizon_s: float = 5.0
    initial_downlink_ms: float | None = None
    fixed_downlink_ms: float | None = None
    min_lost_tol_ms: float = 5.0
    velocity_resolution: float = 1e-6
    pose_resolution: float | None = 1e-6
    sharp_ms: float = 1.0
    fit_sigma: float = 3.0
    path: str = "controller.latency_compensation"

    def __post_init__(self) -> None:
        p = self.path
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"{p}.enabled", "expected true or false", self.enabled)
        if isinstance(self.window, bool) or not isinstance(self.window, int) or self.window < 1:
            raise ConfigError(f"{p}.window", "expected a positive integer", self.window)
        for name, optional, positive in (("max_horizon_s", False, True), ("initial_downlink_ms", True, False),
                                         ("fixed_downlink_ms", True, False), ("min_lost_tol_ms", False, False),
                                         ("velocity_resolution", False, True), ("pose_resolution", True, True),
                                         ("sharp_ms", False, True), ("fit_sigma", False, True)):
            value = getattr(self, name)
            if value is None and optional:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"{p}.{name}", "expected a finite number" + (" or null" if optional else ""), value)
            if value < 0 or (positive and value == 0):
                raise ConfigError(f"{p}.{name}", "expected a positive number" if positive else
                                  "expected a non-negative number", value)
            object.__setattr__(self, name, float(value))


_KEYS = ("enabled", "window", "max_horizon_s", "initial_downlink_ms", "fixed_downlink_ms", "min_lost_tol_ms",
         "velocity_resolution", "pose_resolution", "sharp_ms", "fit_sigma")


def parse_compensation(value: Any, path: str = "controller.latency_compensation") -> CompensationParams:
    """``latency_compensation`` from the configuration: absent/null (off), a bool, or a mapping."""
    if value is None:
        return CompensationParams(path=path)
    if isinstance(value, bool):
        return CompensationParams(enabled=value, path=path)
    if not isinstance(value, Mapping):
        raise ConfigError(path, "expected true, false or a mapping {enabled, ...}", value)
    check_keys(value, _KEYS, path)
    return CompensationParams(**dict(value), path=path)


def compensation_overrides(raw: Mapping[str, Any]) -> dict[str, Any]:
    """Top-level configuration keys that switch compensation on (the fleet-stress variant),
    keeping any tunables of the file's ``controller.latency_compensation`` block."""
    controller = dict(raw.get("controller") or {})
    block = controller.get("latency_compensation")
    block = dict(block) if isinstance(block, Mapping) else {}
    controller["latency_compensation"] = {**block, "enabled": True}
    return {"controller": controller}


# ------------------------------------------------------------------ records


class SentCommand(NamedTuple):
    """A command as sent: seq, send time on the controller's clock [s], v [m/s], w [rad/s]
    (a named tuple: the delay estimator looks two up for every report pair, and a frozen
    dataclass took 0.7 us to make against 0.3)."""

    seq: int
    t: float
    v: float
    w: float


@dataclass(frozen=True)
class CompensationInfo:
    """What the compensation did at one tick (per robot arrays in config order).

    reported : (n, 3) newest reported poses [x m, y m, theta rad]. predicted : (n, 3) the poses
    the law was computed on. horizon_s : (n,) prediction span from each report's stamp [s].
    downlink_s, uplink_s : (n,) delay estimates ``delta`` and ``up`` [s] (the one-way delays
    when the clocks agree; see the module docstring). presumed_lost : (n,) commands taken as
    lost in this prediction. t_law : controller time the law was evaluated at [s, run time].
    """

    reported: np.ndarray
    predicted: np.ndarray
    horizon_s: np.ndarray
    downlink_s: np.ndarray
    uplink_s: np.ndarray
    presumed_lost: np.ndarray
    t_law: float


class CommandHistory:
    """The commands sent to n robots, the last ``keep`` of each robot's (a ring indexed by seq).

    A robot's commands are numbered +1 per command, so command ``seq`` of robot k sits in slot
    ``seq % keep``; a slot holding another seq means the command is no longer (or not) known.
    """

    def __init__(self, n: int, keep: int = 64) -> None:
        self.keep = int(keep)
        self.seq = np.full((self.keep, n), -1, np.int64)
        self.t = np.zeros((self.keep, n))
        self.v = np.zeros((self.keep, n))
        self.w = np.zeros((self.keep, n))
        self.latest = np.full(n, -1, np.int64)  # newest seq sent to each robot
        self._cols = np.arange(n)

    def record(self, seqs: np.ndarray, t: float, v: np.ndarray, w: np.ndarray) -> None:
        """One command per robot: seqs (n,), sent at t [s], velocities v, w (n,)."""
        slot = seqs % self.keep
        cols = self._cols
        self.seq[slot, cols] = seqs
        self.t[slot, cols] = t
        self.v[slot, cols] = v
        self.w[slot, cols] = w
        self.latest = np.maximum(self.latest, seqs)

    def lookup(self, k: int, seq: int) -> SentCommand | None:
        """Command ``seq`` of robot k, if still kept."""
        if seq < 0:
            return None
        slot = seq % self.keep
        if self.seq.item(slot, k) != seq:
            return None
        return SentCommand(int(seq), self.t.item(slot, k), self.v.item(slot, k), self.w.item(slot, k))

    def pending(self, reflected: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The commands each robot has been sent after the one its report reflects, in seq order:
        ``(valid, seq, t, v, w)``, each (n, J) (J the most any robot has; ``valid`` pads)."""
        depth = np.clip(self.latest - np.maximum(reflected, -1), 0, self.keep)
        width = int(depth.max()) if depth.size else 0
        seqs = reflected[:, None] + 1 + np.arange(width)[None, :]
        slot = seqs % self.keep
        cols = self._cols[:, None]
        valid = (seqs <= self.latest[:, None]) & (self.seq[slot, cols] == seqs)
        return valid, seqs, self.t[slot, cols], self.v[slot, cols], self.w[slot, cols]


# ------------------------------------------------------------------ the model


def _clamp(x: float, m: float) -> float:
    return m if x > m else (-m if x < -m else x)


def firmware_state_of(state: wire.State, executing: SentCommand | None, params: FirmwareParams) -> FirmwareState:
    """The firmware state a report describes, at its stamp (agent time): one row of
    :func:`firmware_arrays_of`."""
    known = executing is not None
    ev, ew = (executing.v, executing.w) if known else (0.0, 0.0)
    rows = firmware_arrays_of(
        np.array([[state.stamp, state.x, state.y, state.theta, state.v, state.w]]), np.array([state.cmd_seq]),
        np.array([state.stopped]), np.array([ev]), np.array([ew]), np.array([known]), params)
    return rows.row(0)


def firmware_arrays_of(reports: np.ndarray, cmd_seq: np.ndarray, stopped: np.ndarray, exec_v: np.ndarray,
                       exec_w: np.ndarray, exec_known: np.ndarray, params: FirmwareParams) -> FirmwareArrays:
    """The firmware states reports describe, at their stamps (agent time).

    ``reports`` (m, 6): stamp [s], x, y [m], theta [rad], v [m/s], w [rad/s] (odometric pose and
    executed velocities, as reported); ``cmd_seq``, ``stopped`` (m,); targets from the command
    being executed (``exec_v, exec_w``, clamped to the limits), zero when stopped or when that
    command is not known (``exec_known`` False).
    """
    stamp, x, y, th, v, w = (reports[:, i].astype(float) for i in range(6))
    hold = stopped | ~exec_known
    tv = np.where(hold, 0.0, np.clip(exec_v, -params.v_max, params.v_max))
    tw = np.where(hold, 0.0, np.clip(exec_w, -params.w_max, params.w_max))
    m = stamp.shape[0]
    return FirmwareArrays(stamp, x, y, th, x.copy(), y.copy(), th.copy(), v, w, tv, tw, stamp.copy(),
                          np.asarray(cmd_seq, np.int64).copy(), np.zeros(m, np.int64), np.asarray(stopped, bool).copy(),
                          np.zeros(m, bool))


def predictor_params(params: FirmwareParams) -> FirmwareParams:
    """The robot model without odometry noise and without the watchdog (a prediction spans
    at most ``max_horizon_s``; the watchdog only matters after 2 s without any command)."""
    return replace(params, odom_noise_v=0.0, odom_noise_w=0.0, watchdog_s=math.inf)


def predict_all(params: FirmwareParams, start: FirmwareArrays, pending: tuple, delta: np.ndarray,
                horizon: np.ndarray, lost_tol: np.ndarray) -> tuple[FirmwareArrays, np.ndarray, np.ndarray]:
    """The firmware states of every robot at agent time ``horizon``, in one vectorised replay.

    Parameters
    ----------
    params : the predictor's robot model (:func:`predictor_params`).
    start : the states of the newest reports (:func:`firmware_arrays_of`), at their stamps.
    pending : ``(valid, seq, t, v, w)`` (n, J): each robot's commands above its report's cmd_seq,
        in seq order (:meth:`CommandHistory.pending`).
    delta : (n,) downlink delay in agent time [s] (a command sent at ts lands at ts + delta).
    horizon : (n,) agent time to predict to [s]; a row at or before its ``start.t`` is not moved.
    lost_tol : (n,) a command due more than this before ``start.t`` [s] but not reflected is lost.

    Returns
    -------
    end : the predicted states (rows not moved are ``start``'s).
    lost : (n,) commands presumed lost (0 for rows not moved).
    moved : (n,) rows propagated (``horizon > start.t``).
    """
    valid, seqs, ts, vs, ws = pending
    moved = horizon > start.t
    due = ts + delta[:, None]
    lost_mask = valid & (due < (start.t - lost_tol)[:, None])
    lands = valid & ~lost_mask
    landing = np.where(lands, np.maximum(start.t[:, None], due), np.inf)
    # the landings of each row, in time order (lost ones removed): sends are in seq order
    order = np.argsort(landing, axis=1, kind="stable")
    landing = np.take_along_axis(landing, order, 1)
    seqs, vs, ws = (np.take_along_axis(a, order, 1) for a in (seqs, vs, ws))
    target = np.where(moved, horizon, start.t)
    end = fw.integrate(params, start, landing, seqs, vs, ws, target)
    lost = np.where(moved, lost_mask.sum(axis=1), 0)
    return end, lost, moved


def predict_state(params: FirmwareParams, start: FirmwareState, pending: list[SentCommand], delta: float,
                  horizon: float, lost_tol: float) -> tuple[FirmwareState, int]:
    """One robot's :func:`predict_all`: the firmware state at agent time ``horizon`` and the
    number of commands presumed lost; at or before ``start.t`` the start itself is returned."""
    if not horizon > start.t:
        return start, 0
    j = len(pending)
    pend = (np.ones((1, j), bool), np.array([[c.seq for c in pending]], np.int64).reshape(1, j),
            np.array([[c.t for c in pending]], float).reshape(1, j),
            np.array([[c.v for c in pending]], float).reshape(1, j), np.array([[c.w for c in pending]], float).reshape(1, j))
    end, lost, _ = predict_all(params, FirmwareArrays.of([start]), pend, np.array([delta]), np.array([horizon]),
                               np.array([lost_tol]))
    return end.row(0, start), int(lost[0])


# ------------------------------------------------------------------ the estimator


class DelayEstimators:
    """Online estimates of ``delta`` (downlink, agent time) and ``up`` for n robots.

    Feed every accepted state with :meth:`on_state` (a few scalar writes: the uplink sample, and
    the report pair to fit, if it has exactly one new command); :meth:`solve` fits every queued
    pair at once, the firmware replayed for all pairs and candidate delays as arrays (see the
    module docstring); read :meth:`downlink_s`, :meth:`uplink_s`, :meth:`spread_s`,
    :meth:`lost_tol_s` (n,). Samples enter each robot's window in the order its reports came.
    """

    def __init__(self, n: int, params: FirmwareParams, settings: CompensationParams, pose_terms: bool = True) -> None:
        self.n = int(n)
        self.params = predictor_params(params)
        self.settings = settings
        w = settings.window
        self._down = np.full((self.n, w), np.nan)
        self._up = np.full((self.n, w), np.nan)
        self._down_next = np.zeros(self.n, np.int64)  # samples ever taken (the ring's write position)
        self._up_next = np.zeros(self.n, np.int64)
        self._prev: list[wire.State | None] = [None] * self.n
        # a robot's pairs are fitted at most every n / MAX_PAIRS_PER_S seconds of its stamps, to
        # within half a report period (stamps lie on the report grid, give or take their jitter)
        self._min_gap = self.n / self.MAX_PAIRS_PER_S - 0.5 * params.report_period_s
        self._last_pair = np.full(self.n, -np.inf)
        self._jobs: list[tuple] = []
        self._waited = 0  # calls of due() since the queue was last emptied
        self._inv_v = 1.0 / settings.velocity_resolution
        self._inv_p = (0.0 if settings.pose_resolution is None or params.noisy or not pose_terms
                       else 1.0 / settings.pose_resolution)
        self._cache: dict[str, np.ndarray] = {}

    @property
    def samples(self) -> np.ndarray:
        """(n,) downlink samples taken per robot."""
        return self._down_next.copy()

    # -- estimates
    def uplink_s(self) -> np.ndarray:
        return self._cached("up", lambda: _median_rows(self._up, self._up_next, 0.0))

    def downlink_s(self) -> np.ndarray:
        s = self.settings
        if s.fixed_downlink_ms is not None:
            return np.full(self.n, 1e-3 * s.fixed_downlink_ms)

        def compute() -> np.ndarray:
            fallback = (np.full(self.n, 1e-3 * s.initial_downlink_ms) if s.initial_downlink_ms is not None
                        else self.uplink_s())
            med = _median_rows(self._down, self._down_next, 0.0)
            return np.where(self._down_next > 0, med, fallback)

        return self._cached("down", compute)

    def spread_s(self) -> np.ndarray:
        """(n,) robust standard deviation of each robot's downlink samples [s] (0 with fewer than 3)."""
        def compute() -> np.ndarray:
            d, written = self._down, self._down_next
            med = _median_rows(d, written, 0.0)
            mad = _median_rows(np.abs(d - med[:, None]), written, 0.0)  # NaN pads stay NaN
            return np.where(np.minimum(written, d.shape[1]) >= 3, _MAD_TO_STD * mad, 0.0)

        return self._cached("spread", compute)

    def lost_tol_s(self) -> np.ndarray:
        return np.maximum(1e-3 * self.settings.min_lost_tol_ms, 4.0 * self.spread_s())

    def _cached(self, key: str, compute) -> np.ndarray:
        value = self._cache.get(key)
        if value is None:
            value = self._cache[key] = compute()
        return value

    # -- input
    def on_state(self, k: int, t_received: float, state: wire.State, history: CommandHistory) -> None:
        """Robot k's newer state, received at controller time ``t_received``."""
        slot = self._up_next[k] % self._up.shape[1]
        self._up[k, slot] = t_received - state.stamp
        self._up_next[k] += 1
        self._cache.pop("up", None)
        self._cache.pop("down", None)  # the uplink is the downlink's fallback
        prev, self._prev[k] = self._prev[k], state
        if prev is None or state.cmd_seq <= prev.cmd_seq or state.stopped or prev.stopped:
            return
        if state.cmd_seq != prev.cmd_seq + 1 or state.stamp - prev.stamp > 1.0:
            return  # only windows with one new command: with jitter, two are not separable
        if state.stamp - self._last_pair[k] < self._min_gap:
            return  # this robot had its share of the fleet's fits lately (a large fleet only)
        last = history.lookup(k, state.cmd_seq)
        if last is None:
            return
        executing = history.lookup(k, prev.cmd_seq)
        lo, hi = prev.stamp - last.t, state.stamp - last.t
        if not hi > lo:
            return
        self._last_pair[k] = state.stamp
        self._jobs.append((k, prev, state, executing, last, lo, hi))

    @property
    def queued(self) -> int:
        return len(self._jobs)

    #: The fleet's fits per second at most: each robot's report pairs are fitted at most every
    #: ``n / MAX_PAIRS_PER_S`` s, to within half a report period (a fit costs about 0.15 ms of
    #: firmware replays). Below 50 robots
    #: every pair of the AmigoBot's 10 Hz reports is fitted; 100 robots fit every other one (the
    #: 31-sample window then spans about 6 s), 1,000 robots one every 2 s.
    MAX_PAIRS_PER_S = 500.0

    #: :meth:`due` fits the queued pairs once this many are waiting (a search's price is mostly
    #: numpy's per-call overhead: on the 100-robot fleet's pairs, 315 us a pair in searches of 16,
    #: 153 in searches of 48; in a 20 s run, 115-139 in searches of about 145 (a BATCH of 128)
    #: against 85-102 in searches of about 225 (256: the 100-robot fleet's queue is then fitted
    #: every MAX_WAIT ticks, 20-25 ms after a tick's commands are out); the lab's 3 robots never
    #: queue this many within MAX_WAIT ticks) ...
    BATCH = 256
    #: ... or once the oldest has waited this many calls (ticks)
    MAX_WAIT = 5

    def due(self) -> int:
        """Fit the queued pairs if enough are waiting or the oldest has waited long enough (a
        small fleet batches a few ticks' pairs into one search); returns the samples taken."""
        if not self._jobs:
            self._waited = 0
            return 0
        self._waited += 1
        if len(self._jobs) < self.BATCH and self._waited < self.MAX_WAIT:
            return 0
        self._waited = 0
        return self.solve()

    def solve(self) -> int:
        """Fit every queued report pair (one vectorised search); returns the samples taken."""
        jobs, self._jobs = self._jobs, []
        if not jobs:
            return 0
        fit = _PairFit(self, jobs)
        samples = fit.solve()
        taken = 0
        for (k, *_), sample in zip(jobs, samples):
            if sample == sample:  # not NaN
                self._down[k, self._down_next[k] % self._down.shape[1]] = sample
                self._down_next[k] += 1
                taken += 1
        if taken:
            self._cache.pop("down", None)
            self._cache.pop("spread", None)
        return taken


def _median_rows(ring: np.ndarray, written: np.ndarray, empty: float) -> np.ndarray:
    """Per row, the median of the samples written so far (NaN pads a ring not yet full), as
    ``numpy.median`` of those samples; ``empty`` for a row without any. One sort for all rows
    (``numpy.nanmedian`` goes through masked arrays, 20 times slower on small rows)."""
    count = np.minimum(written, ring.shape[1])
    ordered = np.sort(ring, axis=1)  # NaN last
    lo = np.maximum(count - 1, 0) // 2
    hi = count // 2
    rows = np.arange(ring.shape[0])
    a, b = ordered[rows, lo], ordered[rows, np.minimum(hi, ring.shape[1] - 1)]
    return np.where(count > 0, np.where(count % 2 == 1, a, (a + b) / 2.0), empty)


#: the executing command of a report pair when it is not known (its v and w count as zero)
_NOT_KNOWN = (0, 0.0, 0.0, 0.0)


class _PairFit:
    """The delay samples of report pairs (p, s), fitted all at once (module docstring).

    For every pair: the cost of a candidate delay is the mismatch, in standard deviations, between
    report s and the firmware replayed from report p with the new command landing at
    ``last.t + delta`` (clamped into the pair's window). The search is a 13-point grid over the
    interval, then parabolic steps on a shrinking three-point stencil around the best point
    (from a quarter grid step down to nanoseconds), each step one firmware replay of all pairs x
    candidates.
    """

    GRID = _GRID
    #: parabolic steps at most: a stencil shrinks at least 16 times a step once its vertex is
    #: inside, so six steps take a quarter grid step (2 ms on a 100 ms window) below 1e-9 s;
    #: a point still walking then keeps the best it found
    STEPS = 6
    TOL = 1e-8  # [s]: the refinement stops for a pair whose stencil is this narrow

    def __init__(self, est: DelayEstimators, jobs: list[tuple]) -> None:
        self.est = est
        m = len(jobs)
        params = est.params
        # the jobs' columns, each table in one conversion: a State's numbers are its first nine
        # fields (seq, stamp, x, y, theta, v, w, cmd_seq, stopped), a SentCommand (seq, t, v, w)
        _, prevs, states, executing, lasts, lo, hi = zip(*jobs)
        p = np.array([st[:9] for st in prevs], float)
        s = np.array([st[:7] for st in states], float)
        exec_known = np.array([e is not None for e in executing])
        e = np.array([c if c is not None else _NOT_KNOWN for c in executing], float)
        c = np.array(lasts, float)
        self.start = firmware_arrays_of(p[:, 1:7], p[:, 7].astype(np.int64), p[:, 8] != 0.0, e[:, 2], e[:, 3],
                                        exec_known, params)
        self.p_stamp = p[:, 1].copy()
        self.s_stamp = s[:, 1].copy()
        self.last_t, self.last_seq = c[:, 1].copy(), c[:, 0].astype(np.int64)
        self.last_v, self.last_w = c[:, 2].copy(), c[:, 3].copy()
        self.lo, self.hi = np.array(lo, float), np.array(hi, float)
        self.target = self._features(s[:, 5], s[:, 6], s[:, 2], s[:, 3], s[:, 4])
        self.m = m

    def _features(self, v, w, x, y, th) -> np.ndarray:
        a, b = self.est._inv_v, self.est._inv_p
        if b == 0.0:
            return np.stack((v * a, w * a), axis=-1)
        return np.stack((v * a, w * a, x * b, y * b, th * b), axis=-1)

    def cost(self, rows: np.ndarray, deltas: np.ndarray) -> np.ndarray:
        """(len(rows), c) costs of candidate delays ``deltas`` (len(rows), c) for the pairs ``rows``."""
        c = deltas.shape[1]
        idx = np.repeat(rows, c)
        start = self.start.take(idx)
        landing = np.clip(self.last_t[idx] + deltas.ravel(), self.p_stamp[idx], self.s_stamp[idx])
        end = fw.integrate(self.est.params, start, landing[:, None], self.last_seq[idx][:, None],
                           self.last_v[idx][:, None], self.last_w[idx][:, None], self.s_stamp[idx])
        f = self._features(end.v, end.w, end.x, end.y, end.theta)
        return ((f - self.target[idx]) ** 2).sum(axis=1).reshape(len(rows), c)

    def solve(self) -> np.ndarray:
        """(m,) the sample of each pair, NaN where it gives none."""
        settings = self.est.settings
        h = 1e-3 * settings.sharp_ms
        m, lo, hi = self.m, self.lo, self.hi
        every = np.arange(m)
        frac = np.linspace(0.0, 1.0, self.GRID)
        grid = lo[:, None] + (hi - lo)[:, None] * frac[None, :]
        costs = self.cost(every, grid)
        c_lo = costs[:, 0]
        # exact at the interval's start: landed at p.stamp (e.g. zero delay)
        exact = c_lo <= 1e-12
        k = np.argmin(costs, axis=1)
        best, f_best = grid[every, k], costs[every, k]
        rows = every[~exact]
        if rows.size:
            best[rows], f_best[rows] = self._refine(rows, grid[rows], best[rows], f_best[rows])
        # one more replay: the sharpness stencil (best -+ h), or for an exact start, lo + h
        probe = np.where(exact[:, None], np.minimum(lo + h, hi)[:, None],
                         np.stack((best - h, best + h), axis=1))
        sides = self.cost(every, probe)
        out = np.full(m, np.nan)
        out[exact] = np.where(sides[exact, 0] >= c_lo[exact] + 1.0, lo[exact], np.nan)
        fits = f_best <= settings.fit_sigma ** 2  # else the model does not explain the report
        need = f_best + 1.0  # sharp: one standard deviation more residual within h each side (or a hard end)
        left_ok = (best - lo < h) | (sides[:, 0] >= need)
        right_ok = (hi - best < h) | (sides[:, 1] >= need)
        ok = ~exact & fits & left_ok & right_ok & ~(hi - lo < 2.0 * h)
        out[ok] = best[ok]
        return out

    def _refine(self, rows: np.ndarray, grid: np.ndarray, best: np.ndarray, f_best: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """Parabolic steps around the grid's best point: the vertex of the parabola through a
        three-point stencil (exact where the cost is quadratic: the executed velocities are
        linear in the landing time while a ramp runs), the stencil shrinking once the vertex
        lies inside it, down to :attr:`TOL` s; the best point evaluated is kept whatever the
        parabola says (kinks, flat costs)."""
        lo_r, hi_r = grid[:, 0], grid[:, -1]
        step = 0.25 * (hi_r - lo_r) / (self.GRID - 1)
        x = best.copy()
        for _ in range(self.STEPS):
            sub = np.flatnonzero(step > self.TOL)
            if sub.size == 0:
                break
            st = step[sub]
            xs = np.clip(np.stack((x[sub] - st, x[sub], x[sub] + st), axis=1), lo_r[sub, None], hi_r[sub, None])
            cs = self.cost(rows[sub], xs)
            q = np.arange(sub.size)
            i = np.argmin(cs, axis=1)
            better = cs[q, i] < f_best[sub]
            b_sub = np.where(better, xs[q, i], best[sub])
            best[sub] = b_sub
            f_best[sub] = np.where(better, cs[q, i], f_best[sub])
            curvature = cs[:, 0] - 2.0 * cs[:, 1] + cs[:, 2]
            convex = curvature > 0.0
            offset = np.where(convex, 0.5 * (cs[:, 0] - cs[:, 2]) / np.where(convex, curvature, 1.0), 0.0)
            inside = convex & (np.abs(offset) < 1.0)
            moved = np.clip(offset, -1.0, 1.0) * st
            x[sub] = np.where(convex, x[sub] + moved, b_sub)
            # inside: shrink to a few times the move (a converged vertex moves by nothing), at
            # least 16 times; flat or concave: 16 times; at the stencil's edge: keep the step
            shrunk = np.clip(4.0 * np.abs(moved), st / 4096.0, st / 16.0)
            shrunk = np.where(np.abs(moved) < self.TOL, 0.0, shrunk)  # the vertex stays put: converged
            step[sub] = np.where(inside, shrunk, np.where(convex, st, st / 16.0))
        return best, f_best
