"""``summary.json`` (../shared/CONTRACTS.md, section 4) from a sampled trajectory, in streaming form.

Every runner reduces its run to samples ``t (m,)`` and ``poses (m, n, 3)`` (continuous mode:
every integration step; virtual and real time: the robots' ground truth at the firmware's
report cycle), and this module computes the same summary from them, so a summary does not
depend on who made it.

Samples arrive in blocks, in time order (:class:`SummaryReducer`), so a run of any length is
summarised in bounded memory: every quantity is a running extreme, a running flag or the
latest value. Beside the measurements stand the theorem's promises: the fixed-time bound of
each heading error (:mod:`fleet.control.theory`) against its measured arrival, and the
rigidity of the framework along the run (lambda_min(R R^T), Lemma 3). A runner that knows the
trajectory between its samples (the continuous runner's dense output) hands its exact
extremes in as :class:`ExactExtremes`. :class:`TruthAligner` turns the robots' own report streams (each robot reports
at its own instants) into such blocks: the grid is every robot's report time in the run window,
plus its two ends, each robot's pose interpolated linearly there (headings unwrapped); grid
times closer than :data:`MIN_GRID_STEP_S` are merged (many robots each on its own phase) so the
work stays proportional to the run's length, not to its robots squared.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from emulator.angles import wrap_angle
from fleet.control.formation import ControlSetup
from fleet.control.rigidity import RigidityGram

__all__ = ["summarize", "SummaryReducer", "ExactExtremes", "TruthAligner", "truth_trajectory", "json_ready",
           "SETTLE_TOL_M", "HEADING_TOL_RAD", "RIGIDITY_STEP_S", "MIN_GRID_STEP_S", "Trajectory", "edge_errors",
           "angle_errors", "VIOLATION_KEYS"]

SETTLE_TOL_M = 0.05
#: A heading error has arrived once |theta~_i| stays below this [rad] (sampled and real time;
#: about 1.1 degrees: the lab's AmigoBots, commanded at 10 Hz over a lossy link, keep their
#: heading errors within about 0.011 rad once they have turned).
HEADING_TOL_RAD = 0.02
#: lambda_min(R R^T) is evaluated at every sample of a formation of up to
#: :data:`fleet.control.rigidity.DENSE_EIG_MAX_EDGES` edges; a larger one at the first sample of
#: every interval of this length of run time [s] (a sparse eigensolve costs about 0.4 ms at 197
#: edges, and the formation's shape changes slowly).
RIGIDITY_STEP_S = 0.5
#: The summary's violation flags (CONTRACTS.md section 4), in order.
VIOLATION_KEYS = ("ppc", "collision", "connectivity", "angle")
#: Grid times of a real- or virtual-time summary closer than this are merged [s] (5 ms: a
#: 3-robot lab run never merges; 100 robots on 100 phases are evaluated 200 times a second).
MIN_GRID_STEP_S = 0.005
#: Samples evaluated at once (bounds the memory of a block: samples x edges).
_BLOCK = 2048


class Trajectory:
    """Samples of a run: t (m,) [s] from the start of the run, poses (m, n, 3) [x m, y m, theta rad]."""

    def __init__(self, t: np.ndarray, poses: np.ndarray) -> None:
        self.t = np.asarray(t, float)
        self.poses = np.asarray(poses, float)
        if self.poses.ndim != 3 or self.poses.shape[0] != self.t.shape[0] or self.poses.shape[2] != 3:
            raise ValueError("poses must be (m, n, 3) with m = len(t)")


def edge_errors(setup: ControlSetup, poses: np.ndarray) -> np.ndarray:
    """(m, l) distance errors e_ij = d_ij - d_des for poses (m, n, 3)."""
    edges = setup.formation.edges
    rel = poses[:, edges[:, 0], :2] - poses[:, edges[:, 1], :2]
    return np.hypot(rel[..., 0], rel[..., 1]) - setup.formation.distances


def angle_errors(setup: ControlSetup, law_name: str, t: np.ndarray, poses: np.ndarray, law=None) -> np.ndarray:
    """(m, n) theta_i - theta_id under the named law (bounds from ``poses[0]``), for every sample."""
    law = law if law is not None else setup.law(law_name, poses[0])
    u = law.virtual_velocity_at(t, poses[:, :, :2], setup.reference.v0_at(t))
    return wrap_angle(poses[:, :, 2] - np.arctan2(u[..., 1], u[..., 0]))


@dataclass(frozen=True)
class ExactExtremes:
    """What a run did between its samples, from a runner that knows its trajectory there.

    max_error, min_error : (l,) extremes of e_ij [m]. worst_edge_margin : (l,) and
    worst_angle_margin : (n,) smallest normalised margins (as :func:`fleet.control.formation.margins`).
    settling_time_s : the root of max |e_ij| = tol after which every error stays inside (None:
    never settles). heading_arrival_s : (n,) when each theta~_i reaches zero and stays there
    (NaN: never). heading_tol_rad : the tolerance of that arrival (0: exactly zero).
    rigidity_min : (value [m^2], t [s]) the smallest lambda_min(R R^T) over the run.
    """

    max_error: np.ndarray
    min_error: np.ndarray
    worst_edge_margin: np.ndarray
    worst_angle_margin: np.ndarray
    settling_time_s: float | None
    heading_arrival_s: np.ndarray
    heading_tol_rad: float
    rigidity_min: tuple[float, float]


def _arrivals(t: np.ndarray, outside: np.ndarray, previous: np.ndarray, previous_outside: np.ndarray,
              first: bool) -> np.ndarray:
    """Per column, the first sample time after the last sample outside, updated by one block.

    ``outside`` (m, c) bool for samples ``t`` (m,); ``previous`` (c,) the times so far (NaN where
    the previous block ended outside or nothing is known yet). Returns the updated (c,) times:
    NaN where the block's last sample is outside.
    """
    m = t.size
    out = previous.copy()
    out[previous_outside] = t[0]  # the previous block ended outside: this block's first sample follows it
    if first:
        out[:] = t[0]
    any_out = outside.any(axis=0)
    last = m - 1 - np.argmax(outside[::-1], axis=0)
    after = np.where(last + 1 < m, t[np.minimum(last + 1, m - 1)], np.nan)
    return np.where(any_out, after, out)


class SummaryReducer:
    """The summary of a run, reduced block by block.

    Feed :meth:`add` with ``t (m,)`` [s, run time: 0 at the first sample] and ``poses (m, n,
    3)``, every block after the previous one in time; :meth:`result` is the summary. The edge
    bounds (eq. 14/17) and the law's barrier terms are fixed by the first sample, as the
    controller fixes them at t0. A runner that knows what happened between its samples adds
    it with :meth:`include_exact`.

    The streaming state is a few arrays per edge and robot: the memory does not grow with the
    run. Per robot the heading error's arrival (the first sample after the last one with
    ``|theta~_i| >= heading_tol_rad``); lambda_min(R R^T) at every sample (or every
    :data:`RIGIDITY_STEP_S` of run time for a large formation), its start value, its minimum
    and when.
    """

    def __init__(self, setup: ControlSetup, law_name: str, settle_tol_m: float = SETTLE_TOL_M,
                 heading_tol_rad: float = HEADING_TOL_RAD) -> None:
        self.setup = setup
        self.law_name = law_name
        self.tol = float(settle_tol_m)
        self.heading_tol = float(heading_tol_rad)
        self.law = None
        self.bounds = None
        self.samples = 0
        self.t_first = self.t_last = math.nan
        self._settle: float | None = None  # the sample time after the last one outside tol
        self._outside_last = False
        self._flags = {"ppc": False, "collision": False, "connectivity": False, "angle": False,
                       "physical_collision": False, "physical_connectivity": False}
        n = setup.n
        self._arrival = np.full(n, np.nan)  # per robot: the sample after the last one outside heading_tol
        self._heading_outside_last = np.zeros(n, bool)
        self.gram = RigidityGram(n, setup.formation.edges)
        self._rigidity_step = 0.0 if self.gram.dense else RIGIDITY_STEP_S
        self._rigidity_bucket = -math.inf  # the last interval of run time evaluated
        self.rigidity_initial = math.nan
        self.rigidity_min = math.nan
        self.rigidity_min_t = math.nan
        self.rigidity_samples = 0
        self._exact: ExactExtremes | None = None

    def add(self, t: np.ndarray, poses: np.ndarray) -> None:
        t = np.asarray(t, float)
        poses = np.asarray(poses, float)
        for start in range(0, t.size, _BLOCK):
            self._block(t[start:start + _BLOCK], poses[start:start + _BLOCK])

    def _block(self, t: np.ndarray, poses: np.ndarray) -> None:
        if t.size == 0:
            return
        setup = self.setup
        if self.law is None:
            self.law = setup.law(self.law_name, poses[0])
            self.bounds = setup.bounds(poses[0])
            self.t_first = float(t[0])
        errors = edge_errors(setup, poses)
        theta_err = angle_errors(setup, self.law_name, t, poses, self.law)
        edge_margin, angle_margin = setup.margins(self.bounds, t, errors, theta_err)
        if self.samples == 0:
            self.initial_angle_errors = theta_err[0].copy()
            self.max_error, self.min_error = errors.max(axis=0), errors.min(axis=0)
            self.worst_edge, self.worst_angle = edge_margin.min(axis=0), angle_margin.min(axis=0)
        else:
            self.max_error = np.maximum(self.max_error, errors.max(axis=0))
            self.min_error = np.minimum(self.min_error, errors.min(axis=0))
            self.worst_edge = np.minimum(self.worst_edge, edge_margin.min(axis=0))
            self.worst_angle = np.minimum(self.worst_angle, angle_margin.min(axis=0))
        self._track_flags(errors, edge_margin, angle_margin)
        self._track_settling(t, errors)
        self._track_heading(t, theta_err)
        self._track_rigidity(t, poses)
        self.final_error, self.final_state = errors[-1].copy(), poses[-1].copy()
        self.samples += int(t.size)
        self.t_last = float(t[-1])

    def _track_flags(self, errors, edge_margin, angle_margin) -> None:
        bounds, ppc, d_des, f = self.bounds, self.setup.ppc, self.setup.formation.distances, self._flags
        d = errors + d_des
        f["ppc"] |= bool(np.any(edge_margin <= 0.0))
        f["collision"] |= bool(np.any(errors <= -bounds.e_lower))
        f["connectivity"] |= bool(np.any(errors >= bounds.e_upper))
        f["angle"] |= bool(np.any(angle_margin <= 0.0))
        f["physical_collision"] |= bool(np.any(d <= ppc.safe_distance))
        f["physical_connectivity"] |= bool(np.any(d >= ppc.sensing_range))

    def _track_settling(self, t: np.ndarray, errors: np.ndarray) -> None:
        """First time after which every |e_ij| stays below tol: the sample after the last one outside."""
        outside = np.any(np.abs(errors) >= self.tol, axis=1)
        if self._outside_last:  # the previous block ended outside: this block's first sample follows it
            self._settle = float(t[0])
        if outside.any():
            last = int(np.flatnonzero(outside)[-1])
            self._settle = float(t[last + 1]) if last + 1 < t.size else None
        elif self.samples == 0:
            self._settle = float(t[0])
        self._outside_last = bool(outside[-1])

    def _track_heading(self, t: np.ndarray, theta_err: np.ndarray) -> None:
        """Per robot, the first sample after the last one with |theta~_i| >= heading_tol (NaN
        errors count as outside)."""
        outside = ~(np.abs(theta_err) < self.heading_tol)
        self._arrival = _arrivals(t, outside, self._arrival, self._heading_outside_last, self.samples == 0)
        self._heading_outside_last = outside[-1].copy()

    def _track_rigidity(self, t: np.ndarray, poses: np.ndarray) -> None:
        """lambda_min(R R^T) at the block's samples (a large formation: the first sample of each
        interval of RIGIDITY_STEP_S), its first value and its running minimum with its time."""
        if self._rigidity_step > 0.0:
            bucket = np.floor(t / self._rigidity_step)
            new = np.concatenate(([bucket[0] > self._rigidity_bucket], bucket[1:] > bucket[:-1]))
            pick = np.flatnonzero(new)
            self._rigidity_bucket = float(bucket[-1])
        else:
            pick = np.arange(t.size)
        if pick.size == 0:
            return
        lam = self.gram.min_eigenvalue(poses[pick, :, :2])
        if self.rigidity_samples == 0:
            self.rigidity_initial = float(lam[0])
        self.rigidity_samples += int(pick.size)
        finite = np.isfinite(lam)
        if finite.any():
            k = int(np.flatnonzero(finite)[np.argmin(lam[finite])])
            if not lam[k] >= self.rigidity_min:  # strictly smaller (or the first): the earliest minimum stays
                self.rigidity_min, self.rigidity_min_t = float(lam[k]), float(t[pick[k]])

    def include_exact(self, exact: ExactExtremes) -> None:
        """Merge what the runner knows between the samples (after the samples themselves): the
        extremes and flags take the worse of both; settling time, heading arrivals and the
        rigidity minimum take the exact values."""
        if self.samples == 0:
            raise ValueError("add the samples before their exact extremes")
        self.max_error = np.maximum(self.max_error, exact.max_error)
        self.min_error = np.minimum(self.min_error, exact.min_error)
        self.worst_edge = np.minimum(self.worst_edge, exact.worst_edge_margin)
        self.worst_angle = np.minimum(self.worst_angle, exact.worst_angle_margin)
        both = np.stack((self.max_error, self.min_error))  # the flags of the merged extremes
        self._track_flags(both, self.worst_edge[None], self.worst_angle[None])
        value, when = exact.rigidity_min
        if value < self.rigidity_min or not math.isfinite(self.rigidity_min):
            self.rigidity_min, self.rigidity_min_t = float(value), float(when)
        self._exact = exact

    # ------------------------------------------------------------------ results

    def _heading_result(self) -> tuple[list, float]:
        if self._exact is not None:
            arrival, tol = np.asarray(self._exact.heading_arrival_s, float), self._exact.heading_tol_rad
        else:
            arrival, tol = np.where(self._heading_outside_last, np.nan, self._arrival), self.heading_tol
        return [float(a) if math.isfinite(a) else None for a in arrival], tol

    def _rigidity_result(self) -> dict:
        fraction = self.setup.controller.rigidity_monitor.min_fraction
        initial, value = self.rigidity_initial, self.rigidity_min
        ratio = value / initial if initial > 0.0 and math.isfinite(value) else math.nan
        return {"value": value, "t": self.rigidity_min_t, "initial": initial, "ratio": ratio,
                "min_fraction": fraction, "low": bool(ratio < fraction) if math.isfinite(ratio) else None,
                "samples": self.rigidity_samples}

    def result(self, name: str, mode: str, compute_s: float, extra: Mapping | None = None) -> dict:
        """The summary (keys of CONTRACTS.md section 4 and more).

        A flag for a bound the law does not have is None: the baseline of eq. (60) has no angle
        envelope theta_max beta_theta(t) (its v = |u| cos theta~ has no singularity to avoid), so
        its ``angle`` flag and angle margins are None and its ``worst_margin`` is over the edges.
        Its distance errors are measured against the same prescribed (eq. 20) and safety (eq. 14)
        bounds as the paper's law, as the paper's Figs. 3(b)-9(b) do.
        """
        if self.samples == 0:
            raise ValueError("no samples to summarise")
        f, bounds = self._flags, self.bounds
        envelope = bool(self.law.heading_envelope)
        settle = None if self._outside_last else self._settle
        if self._exact is not None:
            settle = self._exact.settling_time_s
        bound = self.law.heading_settling_bound()
        arrival, heading_tol = self._heading_result()
        slack = None
        if bound is not None:
            slack = [float(b) / a if a is not None and a > 0.0 else None for b, a in zip(bound, arrival)]
        violations = {k: f[k] for k in VIOLATION_KEYS}
        if not envelope:
            violations["angle"] = None
        worst = float(self.worst_edge.min())
        if envelope:
            worst = float(min(worst, self.worst_angle.min()))
        summary = {
            "name": name,
            "law": self.law_name,
            "mode": mode,
            "duration_s": self.t_last - self.t_first,
            "robots": list(self.setup.robot_ids),
            "edges": [list(e) for e in self.setup.formation.edges_ids],
            "initial_angle_errors": [float(x) for x in self.initial_angle_errors],  # theta_i(0) - theta_id(0)
            "max_error": self.max_error.tolist(),
            "min_error": self.min_error.tolist(),
            "final_error": self.final_error.tolist(),
            "safety_bounds": {"upper": bounds.e_upper.tolist(), "lower": (-bounds.e_lower).tolist()},
            "violations": violations,
            # the physical meaning of eqs. (8) and (10), beside the bounds of eq. (14)
            "physical_violations": {"collision": f["physical_collision"], "connectivity": f["physical_connectivity"]},
            "final_state": self.final_state.tolist(),
            "settling_time_s": settle,
            "settle_tol_m": self.tol,
            "worst_margin": worst,
            "worst_edge_margin": self.worst_edge.tolist(),
            "worst_angle_margin": self.worst_angle.tolist() if envelope else None,
            # the theorem beside the measurement: T_max after eq. (35), the arrival of each heading
            # error at zero (within heading_tol_rad), their ratio; lambda_min(R R^T) (Lemma 3)
            "settling_bound_s": None if bound is None else [float(b) for b in bound],
            "heading_arrival_s": arrival,
            "heading_tol_rad": heading_tol,
            "bound_slack": slack,
            "rigidity_min_eig": self._rigidity_result(),
            "samples": self.samples,
            "compute_s": float(compute_s),
        }
        if extra:
            summary.update(extra)
        return summary


def summarize(
    setup: ControlSetup,
    name: str,
    law_name: str,
    mode: str,
    trajectory: Trajectory,
    compute_s: float,
    extra: Mapping | None = None,
    exact: ExactExtremes | None = None,
) -> dict:
    """The summary of a run held in memory. ``trajectory.t[0]`` must be the start of the run (t = 0);
    ``exact``: what the runner knows between the samples (:meth:`SummaryReducer.include_exact`)."""
    reducer = SummaryReducer(setup, law_name)
    reducer.add(trajectory.t, trajectory.poses)
    if exact is not None:
        reducer.include_exact(exact)
    return reducer.result(name, mode, compute_s, extra)


_NO_REPORT = -math.inf  # a robot's newest stamp before its first report


class TruthAligner:
    """The robots' ground-truth reports, aligned onto one time grid as they arrive.

    Feed :meth:`add` with each robot's ``(stamp, x, y, theta)`` reports, every robot in its own
    time order (robots interleaved in any way); set the run window with :meth:`start` (t0) and
    :meth:`end` (t_end) when they are known. :meth:`ready` yields the blocks ``(t - t0,
    poses)`` that every robot's reports already cover; :meth:`finish` the rest, up to t_end
    (poses held at the ends). Memory: the reports not yet behind the grid (about one report
    period of every robot), whatever the run's length.

    The reports wait in one flat buffer (robot row, stamp, x, y, unwrapped theta), and a block
    interpolates every robot at once: no per-robot arrays or calls, one ``searchsorted`` for all
    robots (a per-robot ``np.interp`` of each coordinate cost 40 ms a second at 1,000 robots, and a
    ``searchsorted`` per robot still most of a block's time). The interpolation is ``np.interp``'s,
    to the bit.
    """

    _WIDTH = 5  # values per buffered report

    def __init__(self, robot_ids: Sequence[int], min_step_s: float = MIN_GRID_STEP_S) -> None:
        self.robot_ids = tuple(robot_ids)
        self._index = {rid: k for k, rid in enumerate(self.robot_ids)}
        self.min_step = float(min_step_s)
        self._buf = array("d")  # the reports not yet behind the grid, _WIDTH values each
        n = len(self.robot_ids)
        self._last = np.full(n, _NO_REPORT)  # each robot's newest stamp
        self._missing = n  # robots without any report
        self._seen = np.zeros(n, bool)  # robots with a report
        self._unwrap = np.zeros(n)  # heading offset (multiples of 2 pi) per robot
        self._prev_theta = np.zeros(n)  # each robot's latest heading (where seen)
        self.t0: float | None = None
        self.t_end: float | None = None
        self._emitted: float | None = None  # last grid time handed out

    def add(self, robot_id: int, stamp: float, x: float, y: float, theta: float) -> None:
        """One report (:meth:`add_many` of one)."""
        self.add_many((robot_id,), (stamp,), (x,), (y,), (theta,))

    def add_many(self, robot_ids: Sequence[int], stamps: Sequence[float], xs: Sequence[float],
                 ys: Sequence[float], thetas: Sequence[float]) -> None:
        """Reports ``(robot_ids[i], stamps[i], xs[i], ys[i], thetas[i])``, in order, as arrays:
        each robot's are taken in turn (a robot's second report of the batch after every
        robot's first), robots at once. Reports of robots not in the formation are ignored, and a
        report older than its robot's newest (a log's reordered copy) too: the grid is built from
        time-ordered reports."""
        index = self._index
        k = np.fromiter((index.get(rid, -1) for rid in robot_ids), np.int64, len(robot_ids))
        columns = np.array((stamps, xs, ys, thetas), float).reshape(4, -1)
        known = k >= 0
        if not known.all():
            k, columns = k[known], columns[:, known]
        if k.size == 0:
            return
        if k.size == 1 or np.unique(k).size == k.size:
            self._add_distinct(k, columns)
            return
        # each report's rank among its robot's in the batch: the batch taken rank by rank
        order = np.argsort(k, kind="stable")
        sorted_k = k[order]
        starts = np.flatnonzero(np.concatenate(([True], sorted_k[1:] != sorted_k[:-1])))
        sizes = np.diff(np.concatenate((starts, [k.size])))
        rank = np.empty(k.size, np.int64)
        rank[order] = np.arange(k.size) - np.repeat(starts, sizes)
        for r in range(int(sizes.max())):
            pick = rank == r
            self._add_distinct(k[pick], columns[:, pick])

    def _add_distinct(self, k: np.ndarray, columns: np.ndarray) -> None:
        """Reports of distinct robots (rows ``k``; stamps, x, y, theta)."""
        stamp = columns[0]
        fresh = ~(stamp < self._last[k])
        if not fresh.all():
            k, columns = k[fresh], columns[:, fresh]
            stamp = columns[0]
        if k.size == 0:
            return
        theta = columns[3]
        self._last[k] = stamp
        seen = self._seen[k]
        self._missing -= int(k.size - np.count_nonzero(seen))
        # unwrap the heading, as numpy.unwrap would over the whole series (Python's round and
        # numpy's both round half to even)
        jump = theta - self._prev_theta[k]
        wrap = seen & ((jump > math.pi) | (jump < -math.pi))
        if wrap.any():
            self._unwrap[k[wrap]] -= 2.0 * math.pi * np.round(jump[wrap] / (2.0 * math.pi))
        self._seen[k] = True
        self._prev_theta[k] = theta
        rows = np.empty((k.size, self._WIDTH))
        rows[:, 0] = k
        rows[:, 1:4] = columns[:3].T
        rows[:, 4] = theta + self._unwrap[k]
        self._buf.frombytes(rows.tobytes())

    def start(self, t0: float) -> None:
        self.t0 = float(t0)

    def end(self, t_end: float) -> None:
        self.t_end = float(t_end)

    def held(self) -> np.ndarray:
        """Reports held per robot (config order): what the aligner's memory grows with."""
        rows = np.frombuffer(self._buf, float)[::self._WIDTH].astype(np.int64)
        return np.bincount(rows, minlength=len(self.robot_ids))

    def ready(self, until: float | None = None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Blocks whose grid times every robot's reports already reach (and at most ``until``
        and t_end)."""
        if self.t0 is None or self._missing:
            return
        frontier = min(self._last.tolist())
        for limit in (until, self.t_end):
            if limit is not None:
                frontier = min(frontier, limit)
        if frontier <= self.t0 or (self._emitted is not None and frontier <= self._emitted):
            return
        yield from self._emit(frontier, final=False)

    def finish(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """The remaining grid up to t_end (or the last report), poses held beyond the ends.

        Raises
        ------
        ValueError
            Some robot has no ground truth at all.
        """
        for rid, last in zip(self.robot_ids, self._last.tolist()):
            if last == _NO_REPORT:
                raise ValueError(f"no ground truth recorded for robot {rid}")
        if self.t0 is None:
            return
        end = self.t_end if self.t_end is not None else max(self._last.tolist())
        yield from self._emit(end, final=True)

    def _emit(self, until: float, final: bool) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        t0 = self.t0
        lo = t0 if self._emitted is None else self._emitted
        data = np.frombuffer(self._buf, float).reshape(-1, self._WIDTH)
        # every robot's reports together, in time order (each robot's arrive in time order)
        data = data[np.argsort(data[:, 0], kind="stable")]
        row = data[:, 0].astype(np.int64)
        stamps = data[:, 1]
        cand = np.concatenate((stamps[(stamps > lo) & (stamps <= until)], [t0, until] if final else [t0]))
        grid = np.unique(cand[(cand >= t0) & (cand <= until)])
        if self._emitted is not None:
            grid = grid[grid > self._emitted]
        if self.t_end is not None and final:
            grid = grid[grid <= self.t_end]
        grid = self._merge(grid, keep_last=final)
        if grid.size == 0:
            return
        n = len(self.robot_ids)
        counts = np.bincount(row, minlength=n)
        starts = np.cumsum(counts) - counts
        # j[i, k]: robot k's last report at or before grid[i] (-1: none), as np.interp finds it
        # -- every robot's search in one: the times replaced by their ranks among the reports' and
        # the grid's, each report keyed (robot, rank) as one integer, in the order data already has
        values, rank = np.unique(np.concatenate((stamps, grid)), return_inverse=True)
        width = values.size + 1
        keys = row * width + rank[:stamps.size]
        queries = np.arange(n)[None, :] * width + rank[stamps.size:, None]
        j = np.searchsorted(keys, queries.ravel(), side="right").reshape(grid.size, n) - starts - 1
        last = counts - 1
        at = np.minimum(np.maximum(j, 0), last)
        i0 = starts + at
        i1 = starts + np.minimum(at + 1, last)
        x0, x1 = stamps[i0], stamps[i1]
        g = grid[:, None]
        between = (j >= 0) & (j < last) & (x0 != g)  # else np.interp takes the report itself
        y0, y1 = data[i0, 2:], data[i1, 2:]
        with np.errstate(invalid="ignore", divide="ignore"):
            slope = (y1 - y0) / (x1 - x0)[..., None]
            poses = np.where(between[..., None], slope * (g - x0)[..., None] + y0, y0)
        poses[:, :, 2] = wrap_angle(poses[:, :, 2])
        self._emitted = float(grid[-1])
        # keep each robot's last report at or before the grid's end, and every later one
        keep = np.arange(stamps.size) - starts[row] >= np.maximum(j[-1], 0)[row]
        self._buf = array("d", data[keep].tobytes())
        yield grid - t0, poses

    def _merge(self, grid: np.ndarray, keep_last: bool) -> np.ndarray:
        """Drop grid times closer than the minimum step to the one kept before (greedy from the
        run's first grid time, across blocks; at the end, the last time stays)."""
        if grid.size == 0 or self.min_step <= 0.0:
            return grid
        prev = -math.inf if self._emitted is None else self._emitted
        if grid[0] - prev >= self.min_step and (grid.size < 2 or np.min(np.diff(grid)) >= self.min_step):
            return grid
        keep = []
        last = prev
        for i in range(grid.size):
            if grid[i] - last >= self.min_step:
                keep.append(i)
                last = grid[i]
        if keep_last and (not keep or keep[-1] != grid.size - 1):
            keep.append(grid.size - 1)
        return grid[keep]


def truth_trajectory(
    robot_ids: Sequence[int],
    samples: Mapping[int, Sequence[tuple[float, float, float, float]]],
    t0: float,
    t_end: float | None = None,
    min_step_s: float = MIN_GRID_STEP_S,
) -> Trajectory:
    """Align per-robot ground-truth samples (t, x, y, theta) onto one time grid, in memory
    (the :class:`TruthAligner` of the whole run at once). Times are relative to t0."""
    aligner = TruthAligner(robot_ids, min_step_s)
    rows = [(rid, *row) for rid in robot_ids for row in sorted(samples.get(rid, ()))]
    if rows:
        aligner.add_many(*zip(*rows))
    aligner.start(t0)
    if t_end is not None:
        aligner.end(t_end)
    blocks = list(aligner.finish())
    if not blocks:
        raise ValueError("no ground truth in the run window")
    return Trajectory(np.concatenate([b[0] for b in blocks]), np.concatenate([b[1] for b in blocks]))


def json_ready(obj):
    """Replace non-finite floats by None so the summary is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    return obj
