"""The paper's ideal continuous-time closed loop (``fleet-sim --mode continuous``).

Unicycles (eq. 3) driven by the law with no actuator limits and no link.
The Section V start is stiff: the initial errors sit near their bounds, so
|u(0)| is about 1e5 m/s and the robots move in microseconds. Two things
matter for integrating it correctly:

* The barrier's domain. The ideal loop never leaves it (Theorem 1), but a
  trial step of an integrator can. The right-hand side therefore returns NaN
  for any state outside the domain (an edge beyond its z bounds, an angle
  error beyond its prescribed bound); the integrator's error estimate is then
  not finite and the step is rejected and shortened. Without this guard a
  multistep method (LSODA) steps across the barrier at t ~ 1e-6 s and
  integrates the clipped law from then on.
* Extremes between output samples. Every accepted step is kept, so the
  summary's extremes and violation flags cover the whole trajectory.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from .config import FleetConfig
from .controller import build_law
from .summary import Trajectory

__all__ = ["ContinuousResult", "run_continuous", "DEFAULT_METHOD", "DEFAULT_RTOL", "DEFAULT_ATOL"]

DEFAULT_METHOD = "RK45"
DEFAULT_RTOL = 1e-6
DEFAULT_ATOL = 1e-6


@dataclass(frozen=True)
class ContinuousResult:
    """trajectory: every accepted step; compute_s: integration wall time; nfev: right-hand-side calls;
    rejected_outside: right-hand-side calls at trial states outside the barrier's domain."""

    trajectory: Trajectory
    compute_s: float
    nfev: int
    rejected_outside: int
    status: int
    message: str


def closed_loop(config: FleetConfig, law_name: str | None = None, guard: bool = True):
    """The closed-loop vector field x_dot = F(t, x), x = poses (n, 3) flattened.

    Returns (rhs, counters) where counters is a dict with 'nfev' and 'outside'.
    """
    law = build_law(config, law_name)
    n = config.n
    counters = {"nfev": 0, "outside": 0}
    nan = np.full(3 * n, np.nan)
    v0, v0_dot = config.v0, config.v0_dot

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        counters["nfev"] += 1
        poses = x.reshape(n, 3)
        out = law(t, poses, v0(t), v0_dot(t))
        if guard and (out.edge_breach.any() or out.angle_breach.any()):
            counters["outside"] += 1
            return nan
        theta = poses[:, 2]
        dx = np.empty((n, 3))
        dx[:, 0] = out.v * np.cos(theta)
        dx[:, 1] = out.v * np.sin(theta)
        dx[:, 2] = out.w
        return dx.reshape(-1)

    return rhs, counters


def run_continuous(
    config: FleetConfig,
    law_name: str | None = None,
    duration_s: float | None = None,
    method: str = DEFAULT_METHOD,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    guard: bool = True,
) -> ContinuousResult:
    """Integrate the ideal closed loop from the configured initial poses."""
    duration = config.duration_s if duration_s is None else duration_s
    rhs, counters = closed_loop(config, law_name, guard)
    x0 = config.initial_poses().reshape(-1)
    start = time.perf_counter()
    sol = solve_ivp(rhs, (0.0, duration), x0, method=method, rtol=rtol, atol=atol)
    compute_s = time.perf_counter() - start
    poses = sol.y.T.reshape(-1, config.n, 3)
    poses[:, :, 2] = np.pi - np.mod(np.pi - poses[:, :, 2], 2.0 * np.pi)
    return ContinuousResult(
        Trajectory(sol.t, poses), compute_s, counters["nfev"], counters["outside"], sol.status, sol.message
    )
