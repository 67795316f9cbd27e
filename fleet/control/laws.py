"""The formation control laws: the paper's fixed-time prescribed-performance law
(eqs. 26-32) and its baseline, the distance-based law of reference [15] (eq. 60).

Both are pure: ``law(t, poses, v0, v0_dot, weights=None) -> LawOutput``. Everything is
vectorised over edges and robots; the only per-edge reduction is a scatter
onto robots with ``np.bincount``.

``weights`` (:class:`EdgeWeights`, None: all 1) scales each edge's pull on each of its two robots
(:meth:`Graph.scatter_weighted`): an edge whose robot j cannot be trusted (its agent lost, or not
following) pulls robot i not at all, so i is not dragged towards j's stale pose, while j, once it
executes commands again, still corrects along the edge. A pull coming back follows a ramp whose
rate enters the chain-rule theta_id-dot, so the headings track it as eq. (35) says. Errors and
barriers are computed and reported as without weights.

Outside the barrier's domain (a state that sampled or delayed operation can
produce, never the ideal closed loop) the fixed-time law evaluates its
barriers at the nearest interior point, so its commands stay finite, and it
reports the breach per edge and per robot in the output.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from emulator.angles import wrap_angle
from fleet.control.barriers import (
    EdgeBounds,
    PerformanceFunction,
    angle_sigma,
    sigma,
    sigma_dz,
    sigma_dz2,
)
from fleet.control.theory import fixed_time_heading_bound

__all__ = ["Graph", "LawOutput", "EdgeWeights", "FixedTimePPC", "DistanceBaseline"]

# Relative distance from a barrier boundary at which a breached state is
# evaluated. Small enough to push hard away from the boundary, large enough
# that sigma^3 f and its chain-rule derivative stay far from overflow.
_INTERIOR = 1e-6


#: Formations with at most this many edges keep a dense incidence matrix (numpy only: scipy's
#: import is 0.6 s of a process's start-up, and a small product is faster dense); larger ones
#: a sparse one (as fleet.control.rigidity.DENSE_EIG_MAX_EDGES)
DENSE_INCIDENCE_MAX_EDGES = 64


@dataclass(frozen=True)
class Graph:
    """The formation graph.

    Attributes
    ----------
    n : number of robots.
    edges : (l, 2) int array of robot indices (i, j), i.e. rows of 0..n-1.
    d_des : (l,) desired distances [m].
    """

    n: int
    edges: np.ndarray
    d_des: np.ndarray

    def __post_init__(self) -> None:
        # Oriented incidence matrix D (l, n): +1 at i, -1 at j of each edge, so that
        # p_ij = D p and the per-robot sums of eq. (26) are D^T x. One matrix product
        # replaces bincounts for the sums; dense while small, sparse (CSR) beyond: the two
        # give the same numbers (each sum runs over a robot's edges in edge order, the dense
        # product's zeros adding nothing), and at grid100 the sparse one takes 5 us to 13.
        n_edges = self.edges.shape[0]
        rows = np.repeat(np.arange(n_edges), 2)
        cols = self.edges.reshape(-1)
        vals = np.tile([1.0, -1.0], n_edges)
        if n_edges <= DENSE_INCIDENCE_MAX_EDGES:
            d = np.zeros((n_edges, self.n))
            d[rows, cols] = vals
            dt = np.ascontiguousarray(d.T)
        else:
            from scipy.sparse import csr_matrix

            d = csr_matrix((vals, (rows, cols)), shape=(n_edges, self.n))
            dt = d.T.tocsr()
        object.__setattr__(self, "_incidence", d)
        object.__setattr__(self, "_at_i", np.ascontiguousarray(self.edges[:, 0], np.intp))
        object.__setattr__(self, "_at_j", np.ascontiguousarray(self.edges[:, 1], np.intp))
        object.__setattr__(self, "_incidence_t", dt)

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    def relative_positions(self, positions: np.ndarray) -> np.ndarray:
        """p_ij = p_i - p_j of eq. (5), shape (l, 2).

        Two gathers and a difference: the numbers D p gives (each row of D has one +1 and one
        -1, so its product is that one difference), in a sixth of its time at 100 robots."""
        positions = np.asarray(positions, float)
        return positions.take(self._at_i, 0) - positions.take(self._at_j, 0)

    def relative_positions_at(self, positions: np.ndarray) -> np.ndarray:
        """p_ij of every sample: positions (m, n, 2) -> (m, l, 2)."""
        positions = np.asarray(positions, float)
        return positions.take(self._at_i, 1) - positions.take(self._at_j, 1)

    def scatter_at(self, per_edge: np.ndarray) -> np.ndarray:
        """:meth:`scatter` of every sample: (m, l, 2) -> (m, n, 2)."""
        m = per_edge.shape[0]
        flat = np.ascontiguousarray(per_edge.transpose(1, 0, 2)).reshape(self.n_edges, 2 * m)
        return np.asarray(self._incidence_t @ flat).reshape(-1, m, 2).transpose(1, 0, 2)

    def scatter_weighted(self, per_edge: np.ndarray, at_i: np.ndarray, at_j: np.ndarray) -> np.ndarray:
        """:meth:`scatter` with each edge's term scaled by ``at_i`` at its robot i and by ``at_j``
        at its robot j ((l,) each): (l, 2) -> (n, 2)."""
        i, j = self.edges[:, 0], self.edges[:, 1]
        out = np.empty((self.n, 2))
        for d in (0, 1):
            out[:, d] = np.bincount(i, per_edge[:, d] * at_i, self.n) - np.bincount(j, per_edge[:, d] * at_j, self.n)
        return out

    def scatter(self, per_edge: np.ndarray) -> np.ndarray:
        """sum over j in N_i of per_edge terms oriented from i to j.

        ``per_edge`` (l, 2) holds the term of p_ij for robot i; robot j gets its
        negative (p_ji = -p_ij). Returns (n, 2).
        """
        return self._incidence_t @ per_edge


@dataclass(frozen=True)
class EdgeWeights:
    """How much each edge pulls on its robot i and on its robot j, and how fast that changes.

    at_i, at_j : (l,) in [0, 1]; rate_i, rate_j : (l,) their time derivatives [1/s].
    """

    at_i: np.ndarray
    at_j: np.ndarray
    rate_i: np.ndarray
    rate_j: np.ndarray

    def scatter(self, graph: Graph, per_edge: np.ndarray) -> np.ndarray:
        return graph.scatter_weighted(per_edge, self.at_i, self.at_j)

    def scatter_rate(self, graph: Graph, per_edge: np.ndarray) -> np.ndarray:
        """The time derivative of :meth:`scatter` due to the weights alone."""
        return graph.scatter_weighted(per_edge, self.rate_i, self.rate_j)


@dataclass(frozen=True)
class LawOutput:
    """Commands and the quantities behind them, for one instant.

    Attributes
    ----------
    v, w : (n,) linear [m/s] and angular [rad/s] velocity commands; always finite.
    u : (n, 2) the virtual velocity u_i [m/s], world frame.
    theta_d : (n,) desired heading atan2(u_iy, u_ix) [rad].
    theta_d_rate : (n,) its analytic time derivative along the commanded motion [rad/s].
    theta_error : (n,) theta_i - theta_id wrapped to (-pi, pi] [rad].
    distance_errors : (l,) e_ij = d_ij - d_des [m].
    z : (l,) eta_ij / beta_ij (NaN for laws without barriers).
    sigma : (l,) barrier transform (NaN for laws without barriers).
    edge_breach : (l,) bool, the edge's state is outside the barrier's domain.
    angle_breach : (n,) bool, the robot's angle error is outside its prescribed bound.
    """

    v: np.ndarray
    w: np.ndarray
    u: np.ndarray
    theta_d: np.ndarray
    theta_d_rate: np.ndarray
    theta_error: np.ndarray
    distance_errors: np.ndarray
    z: np.ndarray
    sigma: np.ndarray
    edge_breach: np.ndarray
    angle_breach: np.ndarray


def _heading_rate(u: np.ndarray, u_dot: np.ndarray) -> np.ndarray:
    """d/dt atan2(u_y, u_x) = u^T H u_dot / |u|^2 with H = [[0, 1], [-1, 0]]; 0 where u = 0."""
    num = u[:, 0] * u_dot[:, 1] - u[:, 1] * u_dot[:, 0]
    den = np.einsum("ij,ij->i", u, u)
    safe = den > 0.0
    return np.where(safe, num / np.where(safe, den, 1.0), 0.0)


def _finite(a: np.ndarray, limit: float = 1e12) -> np.ndarray:
    """Clip to +-limit and replace NaN by 0, so no command is ever non-finite."""
    out = np.minimum(np.maximum(a, -limit), limit)  # NaN propagates through both
    if np.isnan(out).any():
        out = np.where(np.isnan(out), 0.0, out)
    return out


class FixedTimePPC:
    """The paper's law, eqs. (26)-(32), with the analytic theta_id-dot.

    Parameters
    ----------
    graph : the formation.
    bounds : edge bounds fixed from the initial errors (see :func:`barriers.edge_bounds`).
    k : (l,) edge gains k_ij.
    k1w, k2w : (n,) angular gains.
    theta_max : (n,) angle-error bound [rad], at most pi/2.
    beta, beta_theta : performance functions of the squared distance errors and of the angle errors.
    """

    name = "fixed_time_ppc"

    def __init__(
        self,
        graph: Graph,
        bounds: EdgeBounds,
        k: np.ndarray,
        k1w: np.ndarray,
        k2w: np.ndarray,
        theta_max: np.ndarray,
        beta: PerformanceFunction,
        beta_theta: PerformanceFunction,
    ) -> None:
        self.graph = graph
        self.bounds = bounds
        self.k = np.broadcast_to(np.asarray(k, float), (graph.n_edges,))
        self.k1w = np.broadcast_to(np.asarray(k1w, float), (graph.n,))
        self.k2w = np.broadcast_to(np.asarray(k2w, float), (graph.n,))
        self.theta_max = np.broadcast_to(np.asarray(theta_max, float), (graph.n,))
        self.beta = beta
        self.beta_theta = beta_theta
        self._zu = bounds.z_upper
        self._zl = bounds.z_lower
        self._z_hi = bounds.z_upper * (1.0 - _INTERIOR)
        self._z_lo = -bounds.z_lower * (1.0 - _INTERIOR)

    def virtual_velocity(self, t: float, positions: np.ndarray, v0: np.ndarray) -> np.ndarray:
        """u_i of eq. (26), (n, 2) [m/s]."""
        return self._edge_terms(t, positions, v0)[0]

    def virtual_velocity_at(self, t: np.ndarray, positions: np.ndarray, v0: np.ndarray) -> np.ndarray:
        """u_i of eq. (26) at m samples: t (m,) [s], positions (m, n, 2) [m], v0 (m, 2) [m/s] ->
        (m, n, 2) [m/s] (the barrier terms clipped to the domain, as the law evaluates them)."""
        g = self.graph
        p_ij = g.relative_positions_at(positions)
        d_sq = np.einsum("mij,mij->mi", p_ij, p_ij)
        beta = np.asarray(self.beta(np.asarray(t, float)), float)[:, None]
        z = np.clip((d_sq - g.d_des**2) / beta, self._z_lo, self._z_hi)
        c = self.k * sigma_dz(z, self._zu, self._zl) / beta * sigma(z, self._zu, self._zl) ** 3
        return v0[:, None, :] - g.scatter_at(p_ij * c[..., None])

    def _angle_rate_z(self, z: np.ndarray, s: np.ndarray) -> np.ndarray:
        """G(z) = dz/dt of z = theta~/beta_theta under eq. (32): the fixed-time dynamics of eq. (35)."""
        tmax = self.theta_max
        shrink = ((tmax**2 - z**2) / tmax**2) ** 2
        return -self.k1w * tmax**2 * s - self.k2w * shrink * np.sqrt(np.abs(s)) * np.sign(s)

    # -- what the law promises (the summary measures the run against it)
    #: the angle errors have a prescribed envelope theta_max beta_theta(t) (eq. 28)
    heading_envelope = True

    def heading_settling_bound(self) -> np.ndarray:
        """(n,) T_max of each heading error [s] (after eq. 35; :mod:`fleet.control.theory`)."""
        return fixed_time_heading_bound(self.k1w, self.k2w)

    # -- the closed loop in reduced coordinates (used by the continuous runner)
    finite_time_heading = True

    def heading_domain(self, t: float) -> np.ndarray:
        """(n,) the prescribed angle bound theta_max beta_theta(t) [rad] of eq. (28)."""
        return self.theta_max * self.beta_theta(t)

    def angle_error_rate(self, t: float, theta_err: np.ndarray) -> np.ndarray:
        """d theta~/dt under eq. (32), independent of the positions: b G(theta~/b) + theta~ b'/b."""
        b = self.beta_theta(t)
        z = theta_err / b
        return b * self._angle_rate_z(z, angle_sigma(z, self.theta_max)) + theta_err * self.beta_theta.derivative(t) / b

    @staticmethod
    def position_rates(u: np.ndarray, theta_err: np.ndarray) -> np.ndarray:
        """p_dot_i = Q(theta~_i) u_i of eq. (33): v of eq. (31) along the heading theta_id + theta~."""
        tan = np.tan(theta_err)
        return np.column_stack((u[:, 0] - tan * u[:, 1], tan * u[:, 0] + u[:, 1]))

    def reduced_rates(self, t: float, positions: np.ndarray, theta_err: np.ndarray, v0: np.ndarray):
        """(p_dot (n, 2), theta~_dot (n,)) of the closed loop in reduced coordinates,
        or None when some edge or angle error is outside the barrier's domain."""
        u, *_, breach = self._edge_terms(t, positions, v0)
        if breach.any() or np.any(np.abs(theta_err) >= self.heading_domain(t)):
            return None
        return self.position_rates(u, theta_err), self.angle_error_rate(t, theta_err)

    def _edge_terms(self, t, positions, v0, weights=None):
        g = self.graph
        p_ij = g.relative_positions(positions)
        d_sq = np.einsum("ij,ij->i", p_ij, p_ij)
        beta = self.beta(t)
        z_raw = (d_sq - g.d_des**2) / beta
        breach = (z_raw >= self._zu) | (z_raw <= -self._zl)
        z = np.clip(z_raw, self._z_lo, self._z_hi)
        s = sigma(z, self._zu, self._zl)
        f = sigma_dz(z, self._zu, self._zl)
        c = self.k * f / beta * s**3  # k_ij f / beta sigma^3, per edge
        pull = p_ij * c[:, None]
        u = v0 - (g.scatter(pull) if weights is None else weights.scatter(g, pull))
        return u, p_ij, d_sq, beta, z_raw, z, s, f, c, breach

    def __call__(self, t: float, poses: np.ndarray, v0: np.ndarray, v0_dot: np.ndarray,
                 weights: EdgeWeights | None = None) -> LawOutput:
        """Commands for poses (n, 3) [x m, y m, theta rad] at time t [s].

        v0, v0_dot : (2,) reference velocity [m/s] and its rate [m/s^2], world frame.
        weights : each edge's pull on its robots, see the module docstring (None: fully).
        """
        g = self.graph
        positions = poses[:, :2]
        theta = poses[:, 2]
        u, p_ij, d_sq, beta, z_raw, z, s, f, c, breach = self._edge_terms(t, positions, v0, weights)

        theta_d = np.arctan2(u[:, 1], u[:, 0])
        theta_err = wrap_angle(theta - theta_d)
        b_th = self.beta_theta(t)
        b_th_dot = self.beta_theta.derivative(t)
        tmax = self.theta_max
        z_th_raw = theta_err / b_th
        angle_breach = np.abs(z_th_raw) >= tmax
        z_th = np.clip(z_th_raw, -tmax * (1.0 - _INTERIOR), tmax * (1.0 - _INTERIOR))
        theta_err_in = z_th * b_th
        s_th = angle_sigma(z_th, tmax)

        speed = np.sqrt(np.einsum("ij,ij->i", u, u))
        v = speed / np.cos(theta_err_in)  # eq. (31)

        # theta_id-dot through the chain rule. The robots' velocities are those the
        # commands produce: p_dot_i = v_i [cos theta_i, sin theta_i] (= Q(theta~) u_i, eq. 33).
        p_dot = v[:, None] * np.column_stack((np.cos(theta), np.sin(theta)))
        p_dot_ij = g.relative_positions(p_dot)
        beta_dot = self.beta.derivative(t)
        eta_dot = 2.0 * np.einsum("ij,ij->i", p_ij, p_dot_ij)
        z_dot_beta = eta_dot - beta_dot * z  # beta * dz/dt
        s_dot = f * z_dot_beta / beta  # eq. (25)
        f_over_beta_dot = (sigma_dz2(z, self._zu, self._zl) * z_dot_beta - beta_dot * f) / beta**2
        c_dot = self.k * (f_over_beta_dot * s**3 + f / beta * 3.0 * s**2 * s_dot)
        if weights is None:
            u_dot = v0_dot - g.scatter(p_dot_ij * c[:, None] + p_ij * c_dot[:, None])
        else:  # and the weights' own rate
            u_dot = (v0_dot - weights.scatter(g, p_dot_ij * c[:, None] + p_ij * c_dot[:, None])
                     - weights.scatter_rate(g, p_ij * c[:, None]))
        theta_d_dot = _heading_rate(u, u_dot)

        # eq. (32): w = b G(z) + theta~ b'/b + theta_id-dot, so that dz/dt = G(z) (eq. 35)
        w = b_th * self._angle_rate_z(z_th, s_th) + theta_err_in * b_th_dot / b_th + theta_d_dot
        return LawOutput(
            v=_finite(v),
            w=_finite(w),
            u=_finite(u),
            theta_d=theta_d,
            theta_d_rate=_finite(theta_d_dot),
            theta_error=theta_err,
            distance_errors=np.sqrt(d_sq) - g.d_des,
            z=z_raw,
            sigma=s,
            edge_breach=breach,
            angle_breach=angle_breach,
        )


class DistanceBaseline:
    """The distance-based law of reference [15], eq. (60): no constraints.

    Parameters
    ----------
    graph : the formation.
    k : (l,) edge gains; kw : (n,) heading gains.
    """

    name = "distance_baseline"

    def __init__(self, graph: Graph, k: np.ndarray, kw: np.ndarray) -> None:
        self.graph = graph
        self.k = np.broadcast_to(np.asarray(k, float), (graph.n_edges,))
        self.kw = np.broadcast_to(np.asarray(kw, float), (graph.n,))

    def virtual_velocity(self, t: float, positions: np.ndarray, v0: np.ndarray) -> np.ndarray:
        g = self.graph
        p_ij = g.relative_positions(positions)
        eta = np.einsum("ij,ij->i", p_ij, p_ij) - g.d_des**2
        return v0 - g.scatter(p_ij * (self.k * eta)[:, None])

    def virtual_velocity_at(self, t: np.ndarray, positions: np.ndarray, v0: np.ndarray) -> np.ndarray:
        """:meth:`virtual_velocity` at m samples: positions (m, n, 2), v0 (m, 2) -> (m, n, 2)."""
        g = self.graph
        p_ij = g.relative_positions_at(positions)
        eta = np.einsum("mij,mij->mi", p_ij, p_ij) - g.d_des**2
        return v0[:, None, :] - g.scatter_at(p_ij * (self.k * eta)[..., None])

    # -- what the law promises: no angle envelope (eq. 60's v = |u| cos theta~ has no
    # singularity to keep away from) and no settling bound (the headings decay exponentially)
    heading_envelope = False

    def heading_settling_bound(self) -> None:
        """None: d theta~/dt = -kw theta~ never reaches zero, so there is no settling time to bound."""
        return None

    # -- the closed loop in reduced coordinates (used by the continuous runner)
    finite_time_heading = False

    def angle_error_rate(self, t: float, theta_err: np.ndarray) -> np.ndarray:
        """d theta~/dt = w - theta_id-dot = -kw theta~ under eq. (60)."""
        return -self.kw * theta_err

    @staticmethod
    def position_rates(u: np.ndarray, theta_err: np.ndarray) -> np.ndarray:
        """p_dot_i = |u| cos(theta~) [cos, sin](theta_id + theta~) = cos(theta~) R(theta~) u_i."""
        c, s = np.cos(theta_err), np.sin(theta_err)
        return c[:, None] * np.column_stack((c * u[:, 0] - s * u[:, 1], s * u[:, 0] + c * u[:, 1]))

    def reduced_rates(self, t: float, positions: np.ndarray, theta_err: np.ndarray, v0: np.ndarray):
        """(p_dot (n, 2), theta~_dot (n,)) of the closed loop in reduced coordinates (no barrier)."""
        u = self.virtual_velocity(t, positions, v0)
        return self.position_rates(u, theta_err), self.angle_error_rate(t, theta_err)
    def __call__(self, t: float, poses: np.ndarray, v0: np.ndarray, v0_dot: np.ndarray,
                 weights: EdgeWeights | None = None) -> LawOutput:
        """Commands for poses (n, 3) at time t [s]; ``weights`` as :meth:`FixedTimePPC.__call__`."""
        g = self.graph
        positions = poses[:, :2]
        theta = poses[:, 2]
        scatter = g.scatter if weights is None else partial(weights.scatter, g)
        p_ij = g.relative_positions(positions)
        d_sq = np.einsum("ij,ij->i", p_ij, p_ij)
        eta = d_sq - g.d_des**2
        u = v0 - scatter(p_ij * (self.k * eta)[:, None])
        theta_d = np.arctan2(u[:, 1], u[:, 0])
        theta_err = wrap_angle(theta - theta_d)
        v = np.sqrt(np.einsum("ij,ij->i", u, u)) * np.cos(theta_err)
        p_dot = v[:, None] * np.column_stack((np.cos(theta), np.sin(theta)))
        p_dot_ij = g.relative_positions(p_dot)
        eta_dot = 2.0 * np.einsum("ij,ij->i", p_ij, p_dot_ij)
        u_dot = v0_dot - scatter(self.k[:, None] * (p_dot_ij * eta[:, None] + p_ij * eta_dot[:, None]))
        if weights is not None:  # the weights' own rate
            u_dot = u_dot - weights.scatter_rate(g, p_ij * (self.k * eta)[:, None])
        theta_d_dot = _heading_rate(u, u_dot)
        w = -self.kw * theta_err + theta_d_dot
        nan_l = np.full(g.n_edges, np.nan)
        return LawOutput(
            v=_finite(v),
            w=_finite(w),
            u=_finite(u),
            theta_d=theta_d,
            theta_d_rate=_finite(theta_d_dot),
            theta_error=theta_err,
            distance_errors=np.sqrt(d_sq) - g.d_des,
            z=nan_l,
            sigma=nan_l,
            edge_breach=np.zeros(g.n_edges, bool),
            angle_breach=np.zeros(g.n, bool),
        )
