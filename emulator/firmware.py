"""AmigoBot ARCOS firmware model: velocity ramps, watchdog, odometry. Pure, over arrays of robots.

The model is what the AmigoBot's on-board ARCOS firmware does with a ``VEL``/``RVEL`` pair:
it clamps the requested translational and rotational velocities to the robot's maxima,
ramps the wheel speeds toward them at bounded acceleration (``accel`` when the speed
magnitude grows, ``decel`` when it shrinks; a sign change decelerates to zero first, then
accelerates), integrates the unicycle pose, and stops the robot when no command arrived for
``watchdog_s`` seconds (the ARCOS communication watchdog; the robot stays stopped until the
next command). It reports its odometric pose and executed velocities every
``report_period_s`` (the ARCOS standard SIP cycle, 100 ms).

Where the defaults come from
----------------------------
- ``w_max`` = 300 deg/s: ``MaxRVelocity 300`` in ARIA's ``params/amigo.p`` (AriaCoda).
- ``v_max`` = 0.75 m/s: the AmigoBot's rated top speed as used for the MobileSim
  ``amigo-sh`` model in the project brief. ``amigo.p`` itself lists ``MaxVelocity 1000``
  mm/s as the absolute software cap, which is above what the robot sustains.
- ``accel_v``/``decel_v`` = 0.3/0.75 m/s^2, ``accel_w``/``decel_w`` = 0.87/2.5 rad/s^2
  (about 50 and 143 deg/s^2): ``amigo.p`` sets ``TransAccel``, ``TransDecel``, ``RotAccel``,
  ``RotDecel`` to 0, meaning "use the values in the robot's flash"; the numbers here are the
  flash/MobileSim ``amigo-sh`` values given in the project brief, not re-measured.
- ``watchdog_s`` = 2 s: the ARCOS default communication watchdog.
- ``report_period_s`` = 0.1 s: the ARCOS standard server-information-packet cycle.

Integration
-----------
Time is split into segments of constant acceleration (split at ramp ends, at zero crossings
of a speed and at the watchdog deadline). Inside a segment ``v`` and ``w`` are linear in time,
so ``theta`` is quadratic; ``x``, ``y`` are integrated with 6-point Gauss-Legendre quadrature
on panels over which ``theta`` turns at most :data:`PANEL_DTHETA` rad. When both ``v`` and
``w`` are constant the exact arc formula is used (``sinc`` form, well behaved as ``w -> 0``);
a straight ramp (``w`` = 0) is exact too. Results therefore do not depend on how a time span is
split into calls, up to quadrature error (about 1e-12 m).

Arrays of robots
----------------
The model is written once, over robots: :class:`FirmwareArrays` holds one row per robot and
:func:`advance_all` / :func:`command_all` / :func:`integrate` move every row at once with numpy
(a group agent steps 250 robots in one call; the latency compensation replays the firmware for
the whole fleet). Each row is computed exactly as a robot of its own would be: the element-wise
operations do not depend on how many robots share an array, so grouping robots never changes a
trajectory. :class:`FirmwareState` and :func:`advance`, :func:`receive_command`, :func:`estop`
are the one-robot view of the same functions, for shells that hold a single robot.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from emulator._checks import positive_number
from emulator.angles import wrap_angle
from fleet.errors import ConfigError, unknown_choice, unknown_key

__all__ = [
    "OUTCOMES",
    "command_outcomes",
    "FirmwareParams",
    "FirmwareState",
    "FirmwareArrays",
    "PANEL_DTHETA",
    "advance",
    "advance_all",
    "command_all",
    "estop",
    "initial_state",
    "integrate",
    "receive_command",
    "report",
    "truth",
]

_INF = math.inf
_TWO_PI = 2.0 * math.pi

#: Largest heading change [rad] over one Gauss-Legendre panel.
PANEL_DTHETA = 0.75

# 6-point Gauss-Legendre nodes and weights mapped to [0, 1]. Six points per panel of at most
# PANEL_DTHETA rad keep the error below ~2e-12 m per second of motion over the AmigoBot's whole
# velocity/acceleration envelope (checked against adaptive quadrature); four points need about
# three times as many panels for the same accuracy on a rotation ramp starting from rest.
_GL = tuple(
    (0.5 * (1.0 + float(x)), 0.5 * float(wt)) for x, wt in zip(*np.polynomial.legendre.leggauss(6))
)


@dataclass(frozen=True)
class FirmwareParams:
    """Parameters of the firmware model; defaults are the AmigoBot's (see module docstring).

    Attributes
    ----------
    report_period_s : float
        Period of the firmware's state reports [s], > 0, finite.
    v_max : float
        Largest translational speed magnitude [m/s], > 0; ``math.inf`` for no limit.
    w_max : float
        Largest rotational speed magnitude [rad/s], > 0; ``math.inf`` for no limit.
    accel_v, decel_v : float
        Translational acceleration while the speed magnitude grows / shrinks [m/s^2], > 0;
        ``math.inf`` for an instant change.
    accel_w, decel_w : float
        Rotational acceleration while the magnitude grows / shrinks [rad/s^2], > 0 or inf.
    watchdog_s : float
        The robot stops (decelerating) when no command came for this long [s], > 0;
        ``math.inf`` disables the watchdog.
    odom_noise_v : float
        Odometric distance error: over a path of length ``s`` metres the odometry's distance
        error has standard deviation ``odom_noise_v * sqrt(s)`` metres (so ``odom_noise_v``
        is the fractional error over one metre). >= 0, 0 = exact odometry.
    odom_noise_w : float
        Odometric heading error: over a rotation of ``a`` radians the odometry's heading
        error has standard deviation ``odom_noise_w * sqrt(a)`` radians. >= 0, 0 = exact.
    path : str
        Configuration path used in error messages (not compared).
    """

    report_period_s: float = 0.1
    v_max: float = 0.75
    w_max: float = math.radians(300.0)
    accel_v: float = 0.3
    decel_v: float = 0.75
    accel_w: float = 0.87
    decel_w: float = 2.5
    watchdog_s: float = 2.0
    odom_noise_v: float = 0.0
    odom_noise_w: float = 0.0
    path: str = field(default="robot_model", compare=False, repr=False)

    # name -> (infinity allowed, zero allowed)
    _RULES = {
        "report_period_s": (False, False),
        "v_max": (True, False),
        "w_max": (True, False),
        "accel_v": (True, False),
        "decel_v": (True, False),
        "accel_w": (True, False),
        "decel_w": (True, False),
        "watchdog_s": (True, False),
        "odom_noise_v": (False, True),
        "odom_noise_w": (False, True),
    }

    def __post_init__(self) -> None:
        for name, (inf_ok, zero_ok) in self._RULES.items():
            value = positive_number(getattr(self, name), f"{self.path}.{name}", inf_ok, zero_ok)
            object.__setattr__(self, name, value)
        # derived flags, cached: advance() reads them on every call
        accels = (self.accel_v, self.decel_v, self.accel_w, self.decel_w)
        object.__setattr__(self, "_instant", not all(math.isfinite(a) for a in accels))
        object.__setattr__(self, "_noisy", self.odom_noise_v > 0 or self.odom_noise_w > 0)
        # the (v, w) columns advance_all broadcasts against its stacked rows, read-only
        for name, pair in (("_acc", (self.accel_v, self.accel_w)), ("_dec", (self.decel_v, self.decel_w)),
                           ("_limit", (self.v_max, self.w_max))):
            column = np.array([[pair[0]], [pair[1]]], float)
            column.flags.writeable = False
            object.__setattr__(self, name, column)

    @property
    def limited(self) -> bool:
        """True if any velocity or acceleration limit is finite."""
        return any(
            math.isfinite(getattr(self, n))
            for n in ("v_max", "w_max", "accel_v", "decel_v", "accel_w", "decel_w")
        )

    @property
    def noisy(self) -> bool:
        """True if odometry noise is on."""
        return self._noisy

    @classmethod
    def amigobot(cls, path: str = "robot_model") -> FirmwareParams:
        """The AmigoBot defaults."""
        return cls(path=path)

    @classmethod
    def ideal(cls, path: str = "robot_model") -> FirmwareParams:
        """No velocity or acceleration limit, no odometry noise; the 2 s watchdog stays."""
        return cls(
            v_max=_INF, w_max=_INF, accel_v=_INF, decel_v=_INF, accel_w=_INF, decel_w=_INF,
            path=path,
        )

    @classmethod
    def from_config(cls, value: Any, path: str = "robot_model") -> FirmwareParams:
        """Build from the ``robot_model`` configuration value.

        Parameters
        ----------
        value : str or mapping or FirmwareParams
            ``"amigobot"`` (defaults), ``"ideal"`` (no limits, no noise, 2 s watchdog), or a
            mapping of fields overriding the AmigoBot's. A mapping may name its starting point
            with ``base: amigobot | ideal``. YAML ``.inf`` means "no limit".
        path : str
            Configuration path, for error messages.

        Raises
        ------
        ConfigError
            Unknown name or key (with the closest valid one), wrong type, NaN, infinity
            where not allowed, negative or zero where not allowed.
        """
        if isinstance(value, FirmwareParams):
            return replace(value, path=path)
        bases = {"amigobot": cls.amigobot, "ideal": cls.ideal}
        if isinstance(value, str):
            if value not in bases:
                raise unknown_choice(path, "robot model", value, list(bases))
            return bases[value](path)
        if not isinstance(value, Mapping):
            raise ConfigError(path, "must be 'amigobot', 'ideal' or a mapping of limits", value)
        valid = [f.name for f in fields(cls) if f.name != "path"]
        overrides: dict[str, Any] = {}
        base = "amigobot"
        for key, item in value.items():
            if key == "base":
                if item not in bases:
                    raise ConfigError(f"{path}.base", "must be 'amigobot' or 'ideal'", item)
                base = item
            elif key in valid:
                overrides[key] = item
            else:
                raise unknown_key(f"{path}.{key}", key, valid + ["base"])
        return replace(bases[base](path), **overrides)


@dataclass(frozen=True, slots=True)
class FirmwareState:
    """Immutable firmware state at time ``t``; every function returns a new one.

    Attributes
    ----------
    t : float
        Time of this state [s] (the caller's clock).
    x, y, theta : float
        True pose, world frame [m, m, rad]; ``theta`` is not wrapped.
    ox, oy, otheta : float
        Odometric pose, world frame [m, m, rad] (equal to the true pose without noise).
    v, w : float
        Executed velocities [m/s, rad/s].
    target_v, target_w : float
        Velocities being ramped toward [m/s, rad/s] (already clamped).
    cmd_seq : int
        Sequence number of the command being executed, -1 before any.
    last_cmd_t : float
        Time of the last executed command (or of the initial state) [s]; the watchdog
        deadline is ``last_cmd_t + watchdog_s``.
    stopped : bool
        The watchdog holds the robot (targets zero until the next command).
    estopped : bool
        E-stop latched: the robot never moves again.
    executed, stale, duplicate, ignored, watchdog_stops : int
        Counters: commands executed, older than the current one, equal to it, received while
        e-stopped; watchdog expiries.
    """

    t: float
    x: float
    y: float
    theta: float
    ox: float
    oy: float
    otheta: float
    v: float = 0.0
    w: float = 0.0
    target_v: float = 0.0
    target_w: float = 0.0
    cmd_seq: int = -1
    last_cmd_t: float = 0.0
    stopped: bool = False
    estopped: bool = False
    executed: int = 0
    stale: int = 0
    duplicate: int = 0
    ignored: int = 0
    watchdog_stops: int = 0


def initial_state(pose: Any, t: float) -> FirmwareState:
    """A robot at rest at ``pose`` at time ``t``, odometry equal to the truth.

    Parameters
    ----------
    pose : sequence of 3 floats
        ``[x m, y m, theta rad]``, world frame.
    t : float
        Start time [s]; the watchdog deadline is counted from it.
    """
    x, y, th = (float(c) for c in pose)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
        raise ValueError(f"initial pose must be finite, got {pose!r}")
    return FirmwareState(t=float(t), x=x, y=y, theta=th, ox=x, oy=y, otheta=th, last_cmd_t=float(t))


# --------------------------------------------------------------------------- arrays of robots

_FLOATS = ("t", "x", "y", "theta", "ox", "oy", "otheta", "v", "w", "target_v", "target_w", "last_cmd_t")
_INTS = ("cmd_seq", "watchdog_stops")
_BOOLS = ("stopped", "estopped")


@dataclass(frozen=True)
class FirmwareArrays:
    """The firmware state of n robots, one row each (fields as in :class:`FirmwareState`).

    Float arrays (n,): ``t`` [s], true pose ``x, y, theta`` [m, m, rad], odometric pose ``ox, oy,
    otheta``, executed ``v, w`` [m/s, rad/s], ``target_v, target_w``, ``last_cmd_t`` [s]; int
    arrays: ``cmd_seq``, ``watchdog_stops``; bool arrays: ``stopped``, ``estopped``. Every
    function returns new arrays; none is modified in place.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    ox: np.ndarray
    oy: np.ndarray
    otheta: np.ndarray
    v: np.ndarray
    w: np.ndarray
    target_v: np.ndarray
    target_w: np.ndarray
    last_cmd_t: np.ndarray
    cmd_seq: np.ndarray
    watchdog_stops: np.ndarray
    stopped: np.ndarray
    estopped: np.ndarray

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    @classmethod
    def at_rest(cls, poses: Any, t: Any) -> FirmwareArrays:
        """Robots at rest at ``poses`` (n, 3) [x m, y m, theta rad] at time(s) ``t`` [s]."""
        p = np.array(poses, float).reshape(-1, 3)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"initial poses must be finite, got {poses!r}")
        n = p.shape[0]
        times = np.broadcast_to(np.asarray(t, float), (n,)).copy()
        z = np.zeros(n)
        return cls(times, p[:, 0].copy(), p[:, 1].copy(), p[:, 2].copy(), p[:, 0].copy(), p[:, 1].copy(),
                   p[:, 2].copy(), z, z.copy(), z.copy(), z.copy(), times.copy(), np.full(n, -1, np.int64),
                   np.zeros(n, np.int64), np.zeros(n, bool), np.zeros(n, bool))

    @classmethod
    def of(cls, states: list[FirmwareState]) -> FirmwareArrays:
        """Rows from one-robot states."""
        cols = {f: np.array([getattr(s, f) for s in states], float) for f in _FLOATS}
        cols.update({f: np.array([getattr(s, f) for s in states], np.int64) for f in _INTS})
        cols.update({f: np.array([getattr(s, f) for s in states], bool) for f in _BOOLS})
        return cls(**cols)

    def row(self, k: int, base: FirmwareState | None = None) -> FirmwareState:
        """Row k as a :class:`FirmwareState` (counters other than the watchdog's from ``base``)."""
        values = {f: float(getattr(self, f)[k]) for f in _FLOATS}
        values.update({f: int(getattr(self, f)[k]) for f in _INTS})
        values.update({f: bool(getattr(self, f)[k]) for f in _BOOLS})
        if base is None:
            return FirmwareState(**values)
        return replace(base, **values)

    def take(self, idx: np.ndarray) -> FirmwareArrays:
        """The rows ``idx`` (an index array or a bool mask)."""
        return FirmwareArrays(**{f: getattr(self, f)[idx] for f in _FIELDS})

    def put(self, idx: np.ndarray, part: FirmwareArrays) -> FirmwareArrays:
        """These arrays with rows ``idx`` replaced by ``part``."""
        out = {}
        for f in _FIELDS:
            a = getattr(self, f).copy()
            a[idx] = getattr(part, f)
            out[f] = a
        return FirmwareArrays(**out)

    def replace(self, **fields: Any) -> FirmwareArrays:
        return replace(self, **fields)


_FIELDS = _FLOATS + _INTS + _BOOLS


def _ramp_all(v: np.ndarray, target: np.ndarray, acc, dec):
    """Acceleration, duration and end value of each ramp segment from ``v`` toward ``target``
    (a sign change decelerates to zero first); ``acc``, ``dec`` broadcast against ``v``.

    Called with floating-point errors ignored (:func:`advance_all`). On a sign change
    (``v * target < 0``) the step ``target - v`` has the sign of ``-v``, so one ``copysign``
    gives the deceleration toward zero and the ramp toward the target alike.
    """
    d = target - v
    flip = v * target < 0.0
    grow = np.abs(target) > np.abs(v)
    rate = np.where(grow > flip, acc, dec)  # grow and no sign change (booleans: True > False)
    same = d == 0.0
    a = np.copysign(rate, d)
    a[same] = 0.0
    dur = np.abs(np.where(flip, v, d))
    dur /= rate
    dur[same] = _INF
    return a, dur, np.where(flip, 0.0, target)


def _settle(vw: np.ndarray, target: np.ndarray, t0: np.ndarray, acc, dec):
    """The ramps at ``t0`` after the changes that take no time (infinite acceleration, or a
    step too small to move the clock): ``(vw, a, end, ramp_end)``, ``ramp_end = t0 + duration``;
    rows stacked (v, w)."""
    a, dur, end = _ramp_all(vw, target, acc, dec)
    ramp_end = t0 + dur
    for _ in range(3):  # a sign change is at most two instant steps: to zero, then to the target
        instant = ramp_end <= t0
        if not np.count_nonzero(instant):
            break
        vw = np.where(instant, end, vw)
        a, dur, end = _ramp_all(vw, target, acc, dec)
        ramp_end = t0 + dur
    return vw, a, end, ramp_end


_GL_U = np.array([u for u, _ in _GL])
_GL_W = np.array([wt for _, wt in _GL])
_GL_U_COL, _GL_W_COL = _GL_U[:, None], _GL_W[:, None]  # nodes down the first axis (_gl_kernel)


def _gl_segment(th, v0, av, w0, aw, dt):
    """Gauss-Legendre quadrature of ``v cos(theta)``, ``v sin(theta)`` over ``[0, dt]``, each
    element on its own number of panels (at most :data:`PANEL_DTHETA` rad of turn each); the
    terms are summed in node order, panel after panel."""
    th, v0, av, w0, aw, dt = np.broadcast_arrays(*(np.asarray(x, float) for x in (th, v0, av, w0, aw, dt)))
    gx, gy = _gl_kernel(*(np.ravel(a) for a in (th, v0, av, w0, aw, dt)))
    return gx.reshape(th.shape), gy.reshape(th.shape)


def _gl_kernel(th, v0, av, w0, aw, dt):
    """:func:`_gl_segment` for 1-D arrays of one length.

    Panel k is computed only for the elements that have more than k panels: an element past
    its own panels would add exact zeros, so each sum is the same, and a search whose one
    segment turns a long way costs that segment's panels, not that many over every row. The
    nodes run along the first axis, so each node's terms are one contiguous row and the sums
    are one vector addition per node, in node order (as one robot sums them, left to right)."""
    span = np.abs(w0) * dt + 0.5 * np.abs(aw) * dt * dt
    panels = (span / PANEL_DTHETA).astype(np.int64) + 1
    h = dt / panels
    sum_x, sum_y = np.zeros(th.size), np.zeros(th.size)
    rows = None  # the elements with a panel k (None: all of them)
    hc, v0c, avc, w0c, awc, thc = h, v0, av, w0, aw, th
    for k in range(int(panels.max()) if panels.size else 0):
        if k:
            more = panels > k
            if rows is None or np.count_nonzero(more) < rows.size:
                rows = np.flatnonzero(more)
                hc, v0c, avc, w0c, awc, thc = (a[rows] for a in (h, v0, av, w0, aw, th))
        s = _GL_U_COL * hc if k == 0 else k * hc + _GL_U_COL * hc  # (nodes, elements); 0.0 + x is x, x > 0
        vv = _GL_W_COL * (v0c + avc * s)
        tt = thc + (w0c + 0.5 * awc * s) * s
        cx, cy = vv * np.cos(tt), vv * np.sin(tt)
        px, py = (sum_x, sum_y) if rows is None else (sum_x[rows], sum_y[rows])
        for j in range(_GL_U.size):
            px = px + cx[j]
            py = py + cy[j]
        if rows is None:
            sum_x, sum_y = px, py
        else:
            sum_x[rows], sum_y[rows] = px, py
    return sum_x * h, sum_y * h


def _segment(th, v0, av, w0, aw, dt):
    """Displacement ``(dx, dy)`` over ``dt`` with ``v = v0 + av s``, ``theta = th + w0 s + aw s^2/2``
    (arrays of segments, or scalars): the exact arc when v and w are constant, the exact line for a
    straight ramp, nothing for a turn on the spot, quadrature otherwise."""
    th, v0, av, w0, aw, dt = np.broadcast_arrays(*(np.asarray(x, float) for x in (th, v0, av, w0, aw, dt)))
    with np.errstate(invalid="ignore", divide="ignore"):
        return _segments(th, v0, av, w0, aw, dt)


def _arcs(th, v0, w0, dt):
    """The exact displacement over ``dt`` at constant v0 and w0 (a chord of the arc; a line when
    w0 = 0), with a series for sin(x)/x near zero."""
    half = 0.5 * w0 * dt
    h2 = half * half
    sinc = np.where(np.abs(half) < 1e-4, 1.0 - h2 / 6.0 + h2 * h2 / 120.0, np.sin(half) / half)
    d = v0 * dt * sinc
    heading = th + half
    return d * np.cos(heading), d * np.sin(heading)


def _segments(th, v0, av, w0, aw, dt):
    """:func:`_segment` for arrays of one shape (the kernel, without the broadcasting; called
    with floating-point errors ignored).

    A segment of no length (``dt == 0``: a row of a group already at its time, while others
    still move) moves by ``-0.0``, computed for nothing: ``x + (-0.0)`` is ``x`` to the bit for
    every ``x``, so the row's sums are those of the robot alone, which takes no such step (the
    formulas give ``+-0.0``, and ``-0.0 + 0.0`` would turn a coordinate of exactly -0.0 into
    +0.0). In a fleet's firmware replay a fifth of the segments had no length."""
    no_aw = aw == 0.0
    constant = (av == 0.0) & no_aw
    still = (w0 == 0.0) & no_aw  # no turn
    length = dt != 0.0
    n_constant = np.count_nonzero(constant)
    n_length = np.count_nonzero(length)
    if n_constant == constant.size and n_length == length.size:  # every segment an arc (or a line, or a rest)
        return _arcs(th, v0, w0, dt)
    dx = np.full(th.shape, -0.0)
    dy = np.full(th.shape, -0.0)
    # each kind computed on its own elements only (every element is its own sum)
    if n_constant:
        at = np.flatnonzero(constant & length)
        if at.size:
            ax, ay = _arcs(*(a.ravel()[at] for a in (th, v0, w0, dt)))
            dx.ravel()[at] = ax
            dy.ravel()[at] = ay
    line = ~constant & still & length
    if np.count_nonzero(line):
        d = v0 * dt + 0.5 * av * dt * dt
        dx = np.where(line, d * np.cos(th), dx)
        dy = np.where(line, d * np.sin(th), dy)
    curve = ~constant & ~still & length
    at = np.flatnonzero(curve)
    if at.size:
        rest_at = ((v0 == 0.0) & (av == 0.0)).ravel()[at]  # a turn on the spot: no displacement
        if np.count_nonzero(rest_at):
            dx.ravel()[at[rest_at]] = 0.0
            dy.ravel()[at[rest_at]] = 0.0
            at = at[~rest_at]
    if at.size:  # quadrature on the curves only
        gx, gy = _gl_kernel(*(a.ravel()[at] for a in (th, v0, av, w0, aw, dt)))
        dx.ravel()[at] = gx
        dy.ravel()[at] = gy
    return dx, dy


def _noise(params: FirmwareParams, rngs, rows, dth, ds) -> np.ndarray:
    """The odometry's errors over one step of the moving rows: the factor on each row's
    odometric displacement (1 where none), returned, and the heading error added to ``dth`` in
    place; each robot draws from its own generator in the one-robot order: distance first,
    then heading."""
    scale = np.ones(dth.shape)
    for k in rows.tolist():
        rng = rngs[k]
        if params.odom_noise_v > 0.0 and ds[k] > 0.0:
            scale[k] = 1.0 + params.odom_noise_v * float(rng.standard_normal()) / math.sqrt(ds[k])
        if params.odom_noise_w > 0.0 and dth[k] != 0.0:
            dth[k] += params.odom_noise_w * math.sqrt(abs(dth[k])) * float(rng.standard_normal())
    return scale


def _running_sum(start: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """``start + steps[0] + steps[1] + ...`` added left to right, one step at a time (as a
    loop of ``x = x + dx`` would: ``add.accumulate`` is sequential, ``sum`` is pairwise)."""
    return np.add.accumulate(np.concatenate((start[None], steps)), axis=0)[-1]


#: Rows from which :func:`advance_all` drops the rows already at their time from its loop (below
#: it, numpy's per-call overhead is most of a step's cost, and dropping rows costs calls)
COMPACT_MIN_ROWS = 128


def advance_all(params: FirmwareParams, s: FirmwareArrays, t: Any, rngs=None, changes=None) -> FirmwareArrays:
    """Integrate every robot from its ``s.t`` to ``t`` [s] (a scalar or one time per robot).

    Segments of constant acceleration end at ramp ends, at zero crossings of a speed, at the
    watchdog deadline (``last_cmd_t + watchdog_s``, inclusive: the robot stops there and stays
    stopped), at the landing of each command in ``changes`` and at ``t``. A row already at its
    ``t`` moves by nothing (a zero-length step, or none once a large array drops it), so no
    row's arithmetic depends on the others. ``rngs`` (one generator per row) is required when the model
    has odometry noise; only the odometric pose is perturbed, the true pose never.

    ``changes``: optional ``(times, seqs, v, w)``, each (n, k): the commands row j executes on
    the way, in time order (``inf`` times pad a row with fewer); a command landing before the
    row's time lands at it. See :func:`integrate`.

    Raises
    ------
    ValueError
        Some ``t`` is before ``s.t`` (beyond rounding), or noise is on without ``rngs``.
    """
    n = s.n
    target_t = np.broadcast_to(np.asarray(t, float), (n,))
    if (target_t < s.t).any():
        back = target_t < s.t
        late = (s.t - target_t)[back] > 1e-9 * np.maximum(1.0, np.abs(s.t[back]))
        if late.any():
            raise ValueError(f"firmware time cannot go back: {target_t[back][late][0]!r} < {s.t[back][late][0]!r}")
        target_t = np.maximum(target_t, s.t)
    noisy = params._noisy
    if noisy and rngs is None:
        raise ValueError("odometry noise is on: advance_all() needs one rng per robot")
    with np.errstate(invalid="ignore", divide="ignore"):  # inf and 0 / 0 are handled by masks
        return _advance_rows(params, s, target_t, rngs, changes)


def _advance_rows(params: FirmwareParams, s: FirmwareArrays, target_t: np.ndarray, rngs, changes) -> FirmwareArrays:
    """The loop of :func:`advance_all` (``target_t`` checked, one per row). Every test of a
    mask is ``count_nonzero``: on the few rows of a small group, numpy's per-call overhead is
    the whole cost of a step.

    Two passes: the velocities, headings and step lengths do not depend on the position, so
    the loop over segment steps computes only those (and the odometry's draws); the
    displacement of every row over every step is then one vectorised call over (steps, rows),
    summed step after step in order, so each row's arithmetic is the one-step-at-a-time one.

    A large array drops the rows already at their time from the loop once a quarter of them
    are (:data:`COMPACT_MIN_ROWS`): a replay of many candidates runs as many steps as its
    longest row, and the others took steps of no length through all of them. A dropped row
    keeps the values it has when it arrives, where the robot alone stops too; its steps of no
    length move it by -0.0, which leaves every sum as it is (:func:`_segments`)."""
    n = s.n
    noisy = params._noisy
    t0 = s.t
    target_full = target_t
    th, oth = s.theta, s.otheta
    # np.array of equal (n,) rows: what np.vstack builds, without its Python-level checks (a
    # fifth of its time; the stacks were an eighth of a 100-robot integration)
    vw = np.array((s.v, s.w), float)
    target = np.array((s.target_v, s.target_w), float)
    acc, dec, limit = params._acc, params._dec, params._limit
    stopped, wd, cmd_seq, last_cmd_t = s.stopped, s.watchdog_stops, s.cmd_seq, s.last_cmd_t
    deadline = np.where(stopped | s.estopped, _INF, last_cmd_t + params.watchdog_s)
    watchdog = params.watchdog_s < _INF  # without one (the predictor's model) no deadline ever comes
    if changes is not None:
        c_t, c_seq, c_v, c_w = changes
        # one padding column (never landing), so a row's next command is column nxt <= width
        pad = np.full((n, 1), _INF)
        c_t = np.concatenate((np.maximum(c_t, t0[:, None]), pad), axis=1)
        c_seq = np.concatenate((c_seq, np.zeros((n, 1), np.int64)), axis=1)
        c_target = np.array((np.concatenate((c_v, pad), axis=1), np.concatenate((c_w, pad), axis=1)), float)
        c_target = np.minimum(np.maximum(c_target, -limit[..., None]), limit[..., None])  # clamped
        nxt = np.zeros(n, np.int64)  # index of each row's next command
        rows = np.arange(n)
        landing = c_t[:, 0]
    else:
        landing = None
    # per step: heading at its start, v, dv/dt, w, dw/dt, length; noisy: the odometry's frame
    steps: list[tuple[np.ndarray, ...]] = []
    odometry: list[tuple[np.ndarray, ...]] = []
    cap = None  # min(target_t, deadline), kept until a deadline moves
    idx = None  # the rows still in the loop, once some were dropped (None: every row)
    done: dict[str, np.ndarray] | None = None  # the final values, row by row as rows are dropped
    while True:
        while landing is not None:
            lands = landing <= t0  # (t0 never passes target_t)
            if not np.count_nonzero(lands):
                break
            # a command lands (as command_all): targets clamped, seq, the watchdog revived
            target = np.where(lands, c_target[:, rows, nxt], target)
            cmd_seq = np.where(lands, c_seq[rows, nxt], cmd_seq)
            last_cmd_t = np.where(lands, t0, last_cmd_t)
            stopped = stopped & ~lands
            if watchdog:
                deadline = np.where(lands, t0 + params.watchdog_s, deadline)
                cap = None
            nxt = nxt + lands
            landing = c_t[rows, nxt]
        if watchdog:
            expired = deadline <= t0
            if np.count_nonzero(expired):
                target = np.where(expired, 0.0, target)
                stopped = stopped | expired
                wd = wd + expired
                deadline = np.where(expired, _INF, deadline)
                cap = None
        vw, a, end, ramp_end = _settle(vw, target, t0, acc, dec)
        moving = t0 < target_t
        n_moving = np.count_nonzero(moving)
        if not n_moving:
            break
        size = moving.size
        if size >= COMPACT_MIN_ROWS and 4 * n_moving <= 3 * size:
            keep, gone = np.flatnonzero(moving), np.flatnonzero(~moving)
            if done is None:
                done = {"theta": s.theta.copy(), "otheta": s.otheta.copy(), "v": s.v.copy(), "w": s.w.copy(),
                        "target_v": s.target_v.copy(), "target_w": s.target_w.copy(),
                        "last_cmd_t": s.last_cmd_t.copy(), "cmd_seq": s.cmd_seq.copy(),
                        "watchdog_stops": s.watchdog_stops.copy(), "stopped": s.stopped.copy()}
            _keep_final(done, gone if idx is None else idx[gone], gone, th, oth, vw, target, last_cmd_t, cmd_seq,
                        wd, stopped)
            idx = keep if idx is None else idx[keep]
            t0, target_t, th, oth = t0[keep], target_t[keep], th[keep], oth[keep]
            vw, a, end, ramp_end, target = vw[:, keep], a[:, keep], end[:, keep], ramp_end[:, keep], target[:, keep]
            stopped, wd, cmd_seq, last_cmd_t, deadline = (stopped[keep], wd[keep], cmd_seq[keep], last_cmd_t[keep],
                                                          deadline[keep])
            if cap is not None:
                cap = cap[keep]
            if landing is not None:
                c_t, c_seq, c_target, nxt, landing = c_t[keep], c_seq[keep], c_target[:, keep], nxt[keep], landing[keep]
                rows = np.arange(keep.size)
            if noisy:
                rngs = [rngs[k] for k in keep.tolist()]
            moving = np.ones(keep.size, bool)
        if cap is None:  # the end of the run or the watchdog's deadline, whichever comes first
            cap = np.minimum(target_t, deadline) if watchdog else target_t
        t_end = np.minimum(cap, np.minimum(ramp_end[0], ramp_end[1]))
        if landing is not None:
            t_end = np.minimum(t_end, landing)
        # a row already at its time (t0 == target_t) has t_end == t0 here: every bound above is at
        # or past t0 (landings and deadlines at t0 were taken in, a ramp ends at t0 + dur >= t0)
        dt = t_end - t0
        v, w, av, aw = vw[0], vw[1], a[0], a[1]
        steps.append((idx, th, v, av, w, aw, dt))
        adt = a * dt  # (0.5 * aw * dt is 0.5 * (aw * dt) to the bit: halving is exact)
        dth = (w + 0.5 * adt[1]) * dt
        th_new = th + dth
        if noisy:
            # the same body-frame motion, expressed in the odometry's frame, then perturbed
            body = th_new - dth
            rot = oth - body
            turn = oth != body
            dth = dth.copy()
            scale = _noise(params, rngs, np.flatnonzero(moving), dth, np.abs((v + 0.5 * av * dt) * dt))
            odometry.append((idx, turn, np.cos(rot), np.sin(rot), scale))
        th = th_new
        oth = oth + dth
        vw = np.where(t_end >= ramp_end, end, vw + adt)
        t0 = t_end
    x, y, ox, oy = s.x, s.y, s.ox, s.oy
    if steps:
        # th, v, av, w, aw, dt of every row at every step: a dropped row's steps have no length
        columns = _step_columns(steps, n, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)) if done is not None else \
            [np.array(column) for column in list(zip(*steps))[1:]]
        dx, dy = _segments(*columns)
        x, y = _running_sum(x, dx), _running_sum(y, dy)
        if noisy:
            turn, c, sn, scale = (_step_columns(odometry, n, (False, 1.0, 0.0, 1.0)) if done is not None else
                                  [np.array(column) for column in list(zip(*odometry))[1:]])
            dx, dy = np.where(turn, c * dx - sn * dy, dx) * scale, np.where(turn, sn * dx + c * dy, dy) * scale
        ox, oy = _running_sum(ox, dx), _running_sum(oy, dy)
    if done is None:
        return FirmwareArrays(target_t.copy(), x, y, th, ox, oy, oth, vw[0].copy(), vw[1].copy(), target[0].copy(),
                              target[1].copy(), last_cmd_t, cmd_seq, wd, stopped, s.estopped)
    _keep_final(done, idx, slice(None), th, oth, vw, target, last_cmd_t, cmd_seq, wd, stopped)
    return FirmwareArrays(target_full.copy(), x, y, done["theta"], ox, oy, done["otheta"],
                          done["v"], done["w"], done["target_v"], done["target_w"], done["last_cmd_t"],
                          done["cmd_seq"], done["watchdog_stops"], done["stopped"], s.estopped)


def _keep_final(done: dict[str, np.ndarray], into, rows, th, oth, vw, target, last_cmd_t, cmd_seq, wd,
                stopped) -> None:
    """The final values of the loop's ``rows`` (an index or a slice) into rows ``into`` of ``done``."""
    done["theta"][into], done["otheta"][into] = th[rows], oth[rows]
    done["v"][into], done["w"][into] = vw[0, rows], vw[1, rows]
    done["target_v"][into], done["target_w"][into] = target[0, rows], target[1, rows]
    done["last_cmd_t"][into], done["cmd_seq"][into] = last_cmd_t[rows], cmd_seq[rows]
    done["watchdog_stops"][into], done["stopped"][into] = wd[rows], stopped[rows]


def _step_columns(steps: list[tuple], n: int, fill: tuple) -> list[np.ndarray]:
    """(steps, n) arrays of the loop's recorded ``(idx, column...)`` steps, each step's values
    at its rows ``idx`` (None: every row) and ``fill`` elsewhere."""
    out = [np.full((len(steps), n), f) for f in fill]
    for i, (idx, *values) in enumerate(steps):
        for a, value in zip(out, values):
            if idx is None:
                a[i] = value
            else:
                a[i, idx] = value
    return out


def command_all(params: FirmwareParams, s: FirmwareArrays, seq: Any, v: Any, w: Any) -> FirmwareArrays:
    """Every row executes a new command now (at its ``s.t``): targets ``v, w`` clamped to the
    maxima, ``cmd_seq = seq``, the watchdog revived. Whether a command is executed at all (newer
    than the current one, no e-stop) is the caller's decision (:func:`receive_command`)."""
    vm, wm = params.v_max, params.w_max
    tv = np.clip(np.asarray(v, float), -vm, vm) * np.ones(s.n)
    tw = np.clip(np.asarray(w, float), -wm, wm) * np.ones(s.n)
    out = replace(s, target_v=tv, target_w=tw, cmd_seq=np.broadcast_to(np.asarray(seq, np.int64), (s.n,)).copy(),
                  last_cmd_t=s.t.copy(), stopped=np.zeros(s.n, bool))
    if params._instant:
        out = advance_all(params, out, out.t)  # infinite acceleration: jump now
    return out


def integrate(params: FirmwareParams, s: FirmwareArrays, changes_t: np.ndarray, changes_seq: np.ndarray,
              changes_v: np.ndarray, changes_w: np.ndarray, t_end: Any, rngs=None) -> FirmwareArrays:
    """Integrate every robot to ``t_end`` through its executed commands (breakpoints).

    ``changes_*`` are (n, k): the landing time [s] (``inf`` pads a row with fewer changes),
    seq, v [m/s] and w [rad/s] of each command row j executes, in time order; a command lands at
    ``max(its time, the row's time)``. The one-robot sequence of ``receive_command`` and
    ``advance``, for all rows in one pass (:func:`advance_all` with ``changes``).
    """
    if changes_t.shape[1] == 0:
        return advance_all(params, s, t_end, rngs)
    return advance_all(params, s, t_end, rngs, (changes_t, changes_seq, changes_v, changes_w))


# --------------------------------------------------------------------------- one robot


def advance(
    params: FirmwareParams,
    state: FirmwareState,
    t: float,
    rng: np.random.Generator | None = None,
) -> FirmwareState:
    """Integrate one robot from ``state.t`` to ``t`` (:func:`advance_all` for a row of one).

    Parameters
    ----------
    params : FirmwareParams
    state : FirmwareState
    t : float
        Target time [s], >= ``state.t`` (equal: only the watchdog is checked).
    rng : numpy.random.Generator, optional
        Source of odometry noise; required when ``params.noisy``. Only the odometric pose
        is perturbed, the true pose never.

    Returns
    -------
    FirmwareState
        The state at ``t``. The watchdog expires at ``last_cmd_t + watchdog_s`` (inclusive).
    """
    if params._noisy and rng is None:
        raise ValueError("odometry noise is on: advance() needs an rng")
    out = advance_all(params, FirmwareArrays.of([state]), t, None if rng is None else [rng])
    return out.row(0, state)


def receive_command(
    params: FirmwareParams,
    state: FirmwareState,
    t: float,
    seq: int,
    v: float,
    w: float,
    rng: np.random.Generator | None = None,
) -> tuple[FirmwareState, str]:
    """Hand the firmware a velocity command at time ``t``.

    Parameters
    ----------
    params, state : FirmwareParams, FirmwareState
    t : float
        Arrival time at the robot [s]; the state is first advanced to it.
    seq : int
        Command sequence number; only ``seq > state.cmd_seq`` is executed.
    v, w : float
        Requested velocities [m/s, rad/s], finite; clamped to ``v_max``, ``w_max``.
    rng : numpy.random.Generator, optional
        Odometry noise source for the advance to ``t``.

    Returns
    -------
    state : FirmwareState
    outcome : str
        ``"executed"`` (targets set, watchdog revived, ``last_cmd_t = t``), ``"stale"``
        (older than the current command), ``"duplicate"`` (same seq), or ``"estopped"``
        (e-stop latched: counted in ``ignored``, nothing moves). Only ``executed`` changes
        what the robot does.
    """
    if not (math.isfinite(v) and math.isfinite(w)):
        raise ValueError(f"command velocities must be finite, got v={v!r}, w={w!r}")
    state = advance(params, state, t, rng)
    outcome = command_outcome(state.estopped, state.cmd_seq, seq)
    if outcome == "estopped":
        return replace(state, ignored=state.ignored + 1), outcome
    if outcome != "executed":
        return replace(state, **{outcome: getattr(state, outcome) + 1}), outcome
    out = command_all(params, FirmwareArrays.of([state]), int(seq), v, w)
    return out.row(0, replace(state, executed=state.executed + 1)), "executed"


def command_outcome(estopped: bool, current_seq: int, seq: int) -> str:
    """What the firmware does with command ``seq`` given the one it executes: ``estopped``
    (ignored), ``stale`` (older), ``duplicate`` (the same) or ``executed``. (Plain Python: an
    agent judges every copy that lands alone with it; :func:`command_outcomes` is the same rule
    over arrays.)"""
    if estopped:
        return "estopped"
    if seq < current_seq:
        return "stale"
    if seq == current_seq:
        return "duplicate"
    return "executed"


#: :func:`command_outcomes`'s codes: the names :func:`command_outcome` gives.
OUTCOMES = ("executed", "stale", "duplicate", "estopped")
EXECUTED, STALE, DUPLICATE, ESTOPPED = range(len(OUTCOMES))


def command_outcomes(estopped: np.ndarray, current_seq: np.ndarray, seq: np.ndarray) -> np.ndarray:
    """:func:`command_outcome` of every row, as codes into :data:`OUTCOMES`."""
    return np.where(estopped, ESTOPPED, np.where(seq < current_seq, STALE,
                                                 np.where(seq == current_seq, DUPLICATE, EXECUTED)))


def estop(params: FirmwareParams, state: FirmwareState, t: float,
          rng: np.random.Generator | None = None) -> FirmwareState:
    """Advance to ``t``, then stop at once (velocities and targets 0) and latch forever."""
    state = advance(params, state, t, rng)
    return replace(state, v=0.0, w=0.0, target_v=0.0, target_w=0.0, estopped=True)


def report(state: FirmwareState) -> dict[str, Any]:
    """What the firmware reports: odometric pose and executed velocities.

    Returns
    -------
    dict
        ``x``, ``y`` [m], ``theta`` [rad, wrapped to (-pi, pi]] (odometry, world frame),
        ``v`` [m/s], ``w`` [rad/s], ``cmd_seq`` (int), ``stopped`` (watchdog or e-stop).
    """
    return {
        "x": state.ox,
        "y": state.oy,
        "theta": wrap_angle(state.otheta),
        "v": state.v,
        "w": state.w,
        "cmd_seq": state.cmd_seq,
        "stopped": state.stopped or state.estopped,
    }


def truth(state: FirmwareState) -> dict[str, float]:
    """True pose: ``x``, ``y`` [m], ``theta`` [rad, wrapped to (-pi, pi]], world frame."""
    return {"x": state.x, "y": state.y, "theta": wrap_angle(state.theta)}
