"""The theorem beside the measurement: the fixed-time heading bound, the baseline's missing
envelope, lambda_min(R R^T) along a run, and the per-robot heading arrival of sampled runs.

Everything the tests compare against is computed here independently of the code under test:
the bound from Lemma 4's formula, the heading dynamics from eq. (32) as printed, R R^T from the
rigidity matrix of eq. (2) (fleet.control.rigidity.rigidity_matrix, one row per edge).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import REPO, lab_raw
from numpy.testing import assert_allclose
from scipy.integrate import quad

from emulator.angles import wrap_angle
from fleet.config import load_config, parse_config
from fleet.control.formation import FormationSpec, build_law
from fleet.control.rigidity import RigidityGram, rigidity_matrix
from fleet.control.theory import fixed_time_heading_bound
from fleet.log.layout import DIAGNOSTICS_SCHEMA
from fleet.log.summary import SummaryReducer, Trajectory, angle_errors, summarize
from fleet.run.continuous import run_continuous
from fleet.run.virtual import run_virtual


@pytest.fixture(scope="module")
def lab():
    return load_config(REPO / "configs" / "lab.yaml")


@pytest.fixture(scope="module")
def pentagon():
    return load_config(REPO / "configs" / "pentagon.yaml")


def eq32_arrival(z0: float, k1w: float, k2w: float, zmax: float) -> float:
    """When z = theta~/beta_theta reaches 0 from z0 under eq. (32): the time integral of 1/|dz/dt|.

    With (32) substituted into theta~ = theta - theta_id, dz/dt = -k1w zmax^2 s - k2w ((zmax^2 -
    z^2)/zmax^2)^2 |s|^(1/2) sign(s), s = zmax^2 z/(zmax^2 - z^2) (eq. 30). Near 0 the rate goes
    like sqrt(z), so the integral is taken in z = r^2 (dz = 2 r dr), where it is smooth.
    """
    def rate(z):
        s = zmax**2 * z / (zmax**2 - z**2)
        return k1w * zmax**2 * s + k2w * ((zmax**2 - z**2) / zmax**2) ** 2 * math.sqrt(s)

    r0 = math.sqrt(abs(z0))
    value, _ = quad(lambda r: 2.0 * r / rate(r * r) if r > 0 else 2.0 / (k2w * zmax), 0.0, r0,
                    epsabs=1e-12, epsrel=1e-12, limit=200)
    return value


# ------------------------------------------------------------------ the bound


def test_heading_bound_is_lemma_4_with_the_papers_alpha_and_rho():
    """T_max = 1/(alpha (p-1)) + 1/(rho (1-q)), alpha = 4 k1w, rho = 2^(3/4) k2w, p = 2, q = 3/4."""
    for k1w, k2w in ((1.0, 1.0), (1.0, 0.1), (2.5, 0.3)):
        alpha, rho = 4.0 * k1w, 2.0 ** 0.75 * k2w
        assert fixed_time_heading_bound(k1w, k2w) == pytest.approx(1.0 / alpha + 1.0 / (rho * 0.25), rel=1e-12)
    assert fixed_time_heading_bound(1.0, 1.0) == pytest.approx(2.628, abs=5e-4)  # Section V
    assert fixed_time_heading_bound(1.0, 0.1) == pytest.approx(24.03, abs=5e-3)  # Section VI
    assert_allclose(fixed_time_heading_bound(np.array([1.0, 2.0]), np.array([1.0, 0.5])),
                    [fixed_time_heading_bound(1.0, 1.0), fixed_time_heading_bound(2.0, 0.5)])


@pytest.mark.parametrize("k1w, k2w", [(1.0, 1.0), (1.0, 0.1), (0.2, 3.0)])
def test_the_bound_holds_from_anywhere_inside_the_barrier(k1w, k2w):
    """Fixed time: however close to the barrier a heading error starts, eq. (32) brings it to 0
    before T_max (and the closer it starts, the longer it takes)."""
    zmax = math.pi / 2
    bound = float(fixed_time_heading_bound(k1w, k2w))
    times = [eq32_arrival(f * zmax, k1w, k2w, zmax) for f in (0.01, 0.3, 0.9, 0.999, 1.0 - 1e-9)]
    assert all(a < b for a, b in zip(times, times[1:]))
    assert times[-1] < bound
    assert times[-1] > 0.1 * bound  # a bound, but not a vacuous one


def test_summaries_report_the_bound_per_robot(lab, pentagon):
    s = run_virtual(lab, duration_s=5.0).summary()
    assert s["settling_bound_s"] == pytest.approx([24.034] * 3, abs=1e-3)
    trajectory = run_continuous(pentagon.control, 1.0).trajectory
    s = summarize(pentagon.control, pentagon.name, "fixed_time_ppc", "continuous", trajectory, 0.0)
    assert s["settling_bound_s"] == pytest.approx([2.6284] * 5, abs=1e-4)
    assert len(s["bound_slack"]) == 5


# ------------------------------------------------------------------ the baseline's missing envelope


def test_the_baseline_has_no_angle_flag_and_no_bound(lab):
    """Under eq. (60) the lab's headings leave theta_max beta_theta(t) (the sampled AmigoBots turn
    slowly): a bound the baseline never had, so its flag is null and no angle_breach is raised."""
    run = run_virtual(lab, "distance_baseline", duration_s=10.0)
    s = run.summary()
    traj = run.trajectory
    theta = angle_errors(lab.control, "distance_baseline", traj.t, traj.poses)
    envelope = lab.controller.fixed_time_ppc.theta_max * lab.controller.fixed_time_ppc.beta_theta(traj.t)[:, None]
    assert np.any(np.abs(theta) >= envelope)  # the paper's law would call this a breach
    assert s["violations"]["angle"] is None
    assert s["worst_angle_margin"] is None and s["worst_margin"] == min(s["worst_edge_margin"])
    assert s["events"]["angle_breach"] == 0
    assert s["settling_bound_s"] is None and s["bound_slack"] is None
    assert all(isinstance(s["violations"][k], bool) for k in ("ppc", "collision", "connectivity"))
    # the paper's law keeps its flag
    assert run_virtual(lab, duration_s=3.0).summary()["violations"]["angle"] is False


def test_a_sweep_row_leaves_the_baselines_angle_verdict_empty(lab):
    from fleet.run import stress

    row, _ = stress.run_condition(str(REPO / "configs" / "lab.yaml"), stress.Condition("distance_baseline", 0, 0, 0), 2.0)
    assert row["violation_angle"] is None
    assert isinstance(row["violation_ppc"], bool) and isinstance(row["violation_any"], bool)
    assert stress._csv_value(row["violation_angle"]) == ""


# ------------------------------------------------------------------ rigidity along the run


def _rrt_min(positions: np.ndarray, edges: np.ndarray) -> float:
    r = rigidity_matrix(positions, edges)
    return float(np.linalg.eigvalsh(r @ r.T)[0])


@pytest.mark.parametrize("config_name", ["lab.yaml", "pentagon.yaml", "grid100.yaml"])
def test_gram_eigenvalue_is_that_of_the_rigidity_matrix(config_name):
    """Dense (<= 64 edges) and sparse (grid100: 197 edges) paths against eigvalsh(R R^T)."""
    config = load_config(REPO / "configs" / config_name)
    edges = config.formation.edges
    gram = RigidityGram(config.n, edges)
    assert gram.dense == (config_name != "grid100.yaml")
    assert gram.dense or (gram.banded and gram.bandwidth == 26)
    rng = np.random.default_rng(4)
    base = config.initial_poses()[:, :2]
    positions = base[None] + rng.normal(scale=0.05, size=(3, config.n, 2))
    got = gram.min_eigenvalue(positions)
    want = [_rrt_min(p, edges) for p in positions]
    assert_allclose(got, want, rtol=1e-7)
    r = rigidity_matrix(positions[0], edges)
    assert_allclose(gram.matrices(positions[:1])[0], r @ r.T, atol=1e-12)
    # the rigid motions leave it alone; a flat framework has none left
    c, s = math.cos(0.7), math.sin(0.7)
    moved = base @ np.array([[c, s], [-s, c]]) + np.array([3.0, -2.0])
    assert gram.min_eigenvalue(moved[None])[0] == pytest.approx(gram.min_eigenvalue(base[None])[0], rel=1e-8)
    flat = np.column_stack((np.linspace(0.0, 1.0, config.n) ** 2, np.zeros(config.n)))
    assert abs(gram.min_eigenvalue(flat[None])[0]) < 1e-9
    assert np.isnan(gram.min_eigenvalue(np.full((1, config.n, 2), np.nan))[0])


def _towards_collinear(config, m: int = 101, duration: float = 10.0) -> Trajectory:
    """Robot 1 slides onto the segment between robots 2 and 3 (reached at t = duration / 2) and
    back; robots 2 and 3 stay; every heading along theta_id."""
    t = np.linspace(0.0, duration, m)
    p0 = config.initial_poses()
    target = 0.5 * (p0[1, :2] + p0[2, :2])
    w = 1.0 - np.abs(2.0 * t / duration - 1.0)  # 0 -> 1 -> 0
    poses = np.repeat(p0[None], m, axis=0)
    poses[:, 0, :2] = (1 - w)[:, None] * p0[0, :2] + w[:, None] * target
    law = config.control.law("distance_baseline")
    u = law.virtual_velocity_at(t, poses[:, :, :2], config.control.reference.v0_at(t))
    poses[:, :, 2] = np.arctan2(u[..., 1], u[..., 0])
    return Trajectory(t, poses)


def test_a_formation_flattening_raises_the_rigidity_flag(lab):
    traj = _towards_collinear(lab)
    s = summarize(lab.control, lab.name, "distance_baseline", "sampled", traj, 0.0)
    rig = s["rigidity_min_eig"]
    assert rig["value"] == pytest.approx(0.0, abs=1e-9) and rig["t"] == pytest.approx(5.0)
    assert rig["initial"] == pytest.approx(_rrt_min(lab.initial_poses()[:, :2], lab.formation.edges))
    assert rig["low"] is True and rig["samples"] == traj.t.size
    # halfway there is not flat: the flag follows controller.rigidity_monitor.min_fraction
    half = Trajectory(traj.t[:26], traj.poses[:26])
    lam_half = _rrt_min(traj.poses[25, :, :2], lab.formation.edges)
    ratio = lam_half / rig["initial"]
    for fraction, low in ((0.5 * ratio, False), (min(0.99, 1.5 * ratio), True)):
        raw = lab_raw()
        raw["controller"]["rigidity_monitor"] = {"min_fraction": fraction}
        config = parse_config(raw)
        s = summarize(config.control, config.name, "distance_baseline", "sampled", half, 0.0)
        assert s["rigidity_min_eig"]["low"] is low
        assert s["rigidity_min_eig"]["ratio"] == pytest.approx(ratio)


def _flat_triangle_config():
    """The lab triangle asked for sides 1, 1, 1.9: robot 1 nearly on the segment 2-3 (a rigid but
    ill-conditioned shape), headings along theta_id(0), ideal robots."""
    base = parse_config(lab_raw())
    d = np.array([1.0, 1.0, 1.9])
    spec = FormationSpec(base.formation.edges_ids, base.formation.edges, d, base.formation.desired_positions)
    poses = base.initial_poses()
    theta_d = build_law(spec, base.controller, poses, "fixed_time_ppc")(0.0, poses, base.v0(0.0), base.v0_dot(0.0)).theta_d
    raw = lab_raw()
    raw.pop("network", None)
    raw["robot_model"] = "ideal"
    raw["formation"]["distances"] = d.tolist()
    for robot, th in zip(raw["robots"], theta_d):
        robot["pose"][2] = float(th)
    return parse_config(raw)


def test_a_law_driving_the_formation_towards_collinear_raises_the_flag(lab):
    """The baseline drives the lab triangle to sides 1, 1, 1.9: lambda_min falls below a quarter of
    its start (the default min_fraction); the regular triangle of the lab never does."""
    flat = _flat_triangle_config()
    s = summarize(flat.control, flat.name, "distance_baseline", "continuous",
                  run_continuous(flat.control, 30.0, "distance_baseline").trajectory, 0.0)
    assert s["rigidity_min_eig"]["low"] is True and s["rigidity_min_eig"]["ratio"] < 0.25
    assert max(abs(e) for e in s["final_error"]) < 1e-3  # it got there
    regular = summarize(lab.control, lab.name, "distance_baseline", "continuous",
                        run_continuous(lab.control, 30.0, "distance_baseline").trajectory, 0.0)
    assert regular["rigidity_min_eig"]["low"] is False and regular["rigidity_min_eig"]["ratio"] > 0.9


def test_large_formations_evaluate_rigidity_on_a_time_lattice_whatever_the_blocks():
    """grid100 (197 edges): the first sample of each 0.5 s of run time, however the samples come."""
    config = load_config(REPO / "configs" / "grid100.yaml")
    m = 121
    t = np.linspace(0.0, 6.0, m)  # 50 ms apart: 13 intervals of 0.5 s (the last holds t = 6.0 only)
    poses = np.repeat(config.initial_poses()[None], m, axis=0)
    poses[:, :, 0] += (0.1 * t)[:, None]
    poses[:, 7, 1] += 0.3 * np.sin(t)  # one robot wanders: lambda_min changes
    law = config.control.law()
    u = law.virtual_velocity_at(t, poses[:, :, :2], config.control.reference.v0_at(t))
    poses[:, :, 2] = np.arctan2(u[..., 1], u[..., 0])
    whole = SummaryReducer(config.control, "fixed_time_ppc")
    whole.add(t, poses)
    want = whole.result(config.name, "sampled", 0.0)
    assert want["rigidity_min_eig"]["samples"] == 13
    gram = RigidityGram(config.n, config.formation.edges)
    lattice = np.arange(0, m, 10)
    lam = gram.min_eigenvalue(poses[lattice, :, :2])
    assert want["rigidity_min_eig"]["value"] == pytest.approx(lam.min(), rel=1e-9)
    assert want["rigidity_min_eig"]["t"] == pytest.approx(t[lattice[np.argmin(lam)]])
    for cuts in ([0, 1, 37, 38, 90, m], [0, 60, m], list(range(0, m, 7)) + [m]):
        reducer = SummaryReducer(config.control, "fixed_time_ppc")
        for a, b in zip(cuts[:-1], cuts[1:]):
            reducer.add(t[a:b], poses[a:b])
        assert reducer.result(config.name, "sampled", 0.0) == want




@pytest.mark.parametrize("banded", [True, False])
def test_gram_eigenvalue_of_a_300_robot_grid_is_the_dense_one(banded, monkeypatch):
    """The sparse solve with few Lanczos vectors (ARPACK_NCV) on a larger, softer formation
    (597 edges, lambda_min around 4e-5) against eigvalsh(R R^T): through the band Cholesky
    factor (its 57 off-diagonals) and, for a band wider than BANDED_MAX_BANDWIDTH, SuperLU."""
    from fleet.control import rigidity
    from fleet.control.generate import triangulated_grid

    if not banded:
        monkeypatch.setattr(rigidity, "BANDED_MAX_BANDWIDTH", 10)
    shape = triangulated_grid(300, 1.5)
    positions = np.asarray(shape.positions, float)
    edges = np.asarray(shape.edges)
    gram = RigidityGram(len(positions), edges)
    assert not gram.dense
    assert gram.banded == banded and gram.bandwidth == 57
    rng = np.random.default_rng(11)
    configs = positions[None] + rng.normal(scale=0.05, size=(3, *positions.shape))
    got = gram.min_eigenvalue(configs)
    want = [_rrt_min(p, edges) for p in configs]
    assert_allclose(got, want, rtol=1e-8)

@pytest.mark.process
def test_a_large_formation_imports_its_eigensolver_with_the_formation_not_in_the_loop():
    """The sparse eigensolver's import (0.2 s) made the first ticks of a 100-robot run late; it
    happens when the formation is built (the positive case: after the first eigenvalue, it is
    there either way)."""
    import subprocess
    import sys

    code = ("import sys; import numpy as np; from fleet.config import load_config; "
            "from fleet.control.rigidity import RigidityGram; "
            f"c = load_config({str(REPO / 'configs' / 'grid100.yaml')!r}); "
            "g = RigidityGram(c.n, c.formation.edges); "
            "before = 'scipy.sparse.linalg' in sys.modules; "
            "g.min_eigenvalue(c.initial_poses()[None, :, :2]); "
            "print(before, 'scipy.sparse.linalg' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.split() == ["True", "True"]

def test_every_tick_carries_the_rigidity_of_the_poses_the_law_ran_on(lab):
    records = []
    run_virtual(lab, duration_s=2.0, on_tick=lambda rec: records.append(rec.diagnostics()))
    assert "rigidity_eig" in DIAGNOSTICS_SCHEMA["properties"]
    assert len(records) == 20
    for rec in records:
        assert set(rec) <= set(DIAGNOSTICS_SCHEMA["properties"])
        assert rec["rigidity_eig"] == pytest.approx(_rrt_min(np.asarray(rec["poses"])[:, :2], lab.formation.edges))
        assert all(b is not None for b in rec["theta_bound"])
    base = []
    run_virtual(lab, "distance_baseline", duration_s=0.5, on_tick=lambda rec: base.append(rec.diagnostics()))
    assert all(b is None for rec in base for b in rec["theta_bound"])  # no envelope
    assert all(m is None for rec in base for m in rec["angle_margin"])


# ------------------------------------------------------------------ heading arrival of sampled runs


def _with_heading_errors(config, t: np.ndarray, theta_err: np.ndarray) -> Trajectory:
    """The lab's initial positions moving along v0, each heading theta_id + theta_err (m, n)."""
    m = t.size
    poses = np.repeat(config.initial_poses()[None], m, axis=0)
    poses[:, :, 0] += (0.1 * t)[:, None]
    law = config.control.law("fixed_time_ppc", poses[0])
    u = law.virtual_velocity_at(t, poses[:, :, :2], config.control.reference.v0_at(t))
    poses[:, :, 2] = wrap_angle(np.arctan2(u[..., 1], u[..., 0]) + theta_err)
    return Trajectory(t, poses)


def test_heading_arrival_is_the_first_sample_after_the_last_one_outside_the_tolerance(lab):
    t = np.round(np.arange(0.0, 8.0, 0.1), 10)
    err = np.zeros((t.size, 3))
    err[:, 0] = 0.5 * np.exp(-2.0 * t)      # inside 0.02 rad from t = 1.61 s: first sample 1.7 s
    err[:, 1] = np.where(t < 3.0, -0.3, 0.0)
    err[t == 5.0, 1] = 0.05                  # one excursion at 5 s: arrival 5.1 s
    err[:, 2] = np.where(t < 7.85, 0.1, 0.1)  # never inside
    traj = _with_heading_errors(lab, t, err)
    assert_allclose(angle_errors(lab.control, "fixed_time_ppc", traj.t, traj.poses), err, atol=1e-9)
    s = summarize(lab.control, lab.name, "fixed_time_ppc", "sampled", traj, 0.0)
    assert s["heading_tol_rad"] == 0.02
    assert s["heading_arrival_s"][0] == pytest.approx(1.7)
    assert s["heading_arrival_s"][1] == pytest.approx(5.1)
    assert s["heading_arrival_s"][2] is None
    bound = s["settling_bound_s"]
    assert s["bound_slack"][0] == pytest.approx(bound[0] / 1.7) and s["bound_slack"][2] is None
    # block boundaries anywhere, including right after the excursion
    for cut in (17, 50, 51, 79):
        reducer = SummaryReducer(lab.control, "fixed_time_ppc")
        reducer.add(traj.t[:cut], traj.poses[:cut])
        reducer.add(traj.t[cut:], traj.poses[cut:])
        assert reducer.result(lab.name, "sampled", 0.0) == s, cut


def test_sampled_lab_headings_arrive_well_inside_the_bound(lab):
    """Section VI sampled (AmigoBot limits, the lab's Wi-Fi): 10-24x slack against T_max = 24 s."""
    s = run_virtual(lab, duration_s=20.0).summary()
    arrival = s["heading_arrival_s"]
    assert all(a is not None and 1.0 < a < 4.0 for a in arrival)
    assert all(5.0 < k < 25.0 for k in s["bound_slack"])


# ------------------------------------------------------------------ continuous mode: exact extremes


@pytest.fixture(scope="module")
def section_v_runs(pentagon):
    """Section V under both laws: default settings, and a tight solution (rtol 1e-11) to check them."""
    out = {}
    for law in ("fixed_time_ppc", "distance_baseline"):
        runs = {}
        for name, tol in (("default", {}), ("tight", {"rtol": 1e-11, "atol": 1e-13})):
            result = run_continuous(pentagon.control, pentagon.duration_s, law, **tol)
            assert result.status == 0
            runs[name] = (result, summarize(pentagon.control, pentagon.name, law, "continuous", result.trajectory,
                                            result.compute_s, exact=result.exact))
        out[law] = runs
    return out


@pytest.mark.parametrize("law", ["fixed_time_ppc", "distance_baseline"])
def test_section_v_extremes_and_settling_match_a_tight_solution(section_v_runs, law):
    """Located on the dense output, the extremes do not depend on where the integrator stepped:
    within 1e-5 m of a solution at rtol 1e-11, the settling time within 1 ms."""
    default, tight = section_v_runs[law]["default"][1], section_v_runs[law]["tight"][1]
    assert_allclose(default["max_error"], tight["max_error"], rtol=0, atol=1e-5)
    assert_allclose(default["min_error"], tight["min_error"], rtol=0, atol=1e-5)
    assert abs(default["settling_time_s"] - tight["settling_time_s"]) < 1e-3
    assert default["violations"] == tight["violations"]
    assert default["worst_margin"] == pytest.approx(tight["worst_margin"], abs=1e-5)
    assert default["rigidity_min_eig"]["value"] == pytest.approx(tight["rigidity_min_eig"]["value"], abs=1e-6)


def test_the_baseline_e12_peak_is_the_located_one(section_v_runs, pentagon):
    """Fig. 3(b): e12 of the baseline peaks between the solver's steps; the summary has the peak."""
    result, s = section_v_runs["distance_baseline"]["default"]
    k = s["edges"].index([1, 2])
    at_steps = summarize(pentagon.control, pentagon.name, "distance_baseline", "continuous",
                         Trajectory(result.dense.steps, _dense_poses(result, result.dense.steps)), 0.0)
    assert at_steps["max_error"][k] < s["max_error"][k] - 5e-6  # the steps alone fall short
    assert s["max_error"][k] == pytest.approx(0.45494, abs=1e-5)


def _dense_poses(result, t):
    poses = np.zeros((t.size, result.dense.n, 3))
    poses[:, :, :2] = result.dense.positions(t)
    return poses


@pytest.mark.parametrize("law", ["fixed_time_ppc", "distance_baseline"])
def test_located_extremes_bound_a_fine_sampling_from_above_and_only_just(section_v_runs, pentagon, law):
    """On the same dense output, 40,000 samples never exceed the located extremes, and come within
    1e-6 m of them; the settling time is where the last error leaves the tolerance."""
    result, s = section_v_runs[law]["default"]
    t = np.unique(np.concatenate((np.linspace(0.0, pentagon.duration_s, 40_000), np.geomspace(1e-9, 1e-2, 2000))))
    pos = result.dense.positions(t)
    edges = pentagon.formation.edges
    e = np.linalg.norm(pos[:, edges[:, 0]] - pos[:, edges[:, 1]], axis=2) - pentagon.formation.distances
    assert np.all(e.max(axis=0) <= np.array(s["max_error"]) + 1e-12)
    assert np.all(e.min(axis=0) >= np.array(s["min_error"]) - 1e-12)
    assert_allclose(e.max(axis=0), s["max_error"], atol=1e-6)
    assert_allclose(e.min(axis=0), s["min_error"], atol=1e-6)
    settle = s["settling_time_s"]
    pos_s = result.dense.positions(np.array([settle]))[0]
    e_s = np.linalg.norm(pos_s[edges[:, 0]] - pos_s[edges[:, 1]], axis=1) - pentagon.formation.distances
    assert np.max(np.abs(e_s)) == pytest.approx(s["settle_tol_m"], abs=1e-9)
    later = t > settle + 1e-9
    assert np.all(np.abs(e[later]) < s["settle_tol_m"])
    assert np.any(np.abs(e[t < settle]) >= s["settle_tol_m"])


@pytest.mark.parametrize("config_name", ["pentagon.yaml", "lab.yaml"])
def test_heading_arrival_matches_a_quadrature_of_eq_32(config_name):
    """The located arrival of each theta~_i at zero against the integral of dt = dz / (dz/dt) of
    eq. (32) from z(0) = theta~_i(0) / beta_theta(0): within 5 ms (Sections V and VI)."""
    config = load_config(REPO / "configs" / config_name)
    result = run_continuous(config.control, 4.0)
    s = summarize(config.control, config.name, "fixed_time_ppc", "continuous", result.trajectory, 0.0,
                  exact=result.exact)
    ppc = config.controller.fixed_time_ppc
    want = [eq32_arrival(th0 / ppc.beta_theta(0.0), ppc.k1w[i], ppc.k2w[i], ppc.theta_max[i])
            for i, th0 in enumerate(s["initial_angle_errors"])]
    assert_allclose(s["heading_arrival_s"], want, atol=5e-3)
    assert s["heading_tol_rad"] == 0.0
    assert_allclose(s["bound_slack"], np.array(s["settling_bound_s"]) / np.array(want), rtol=1e-2)
    # the arrival stays: theta~ is zero from then on
    after = result.trajectory.t > max(want) + 0.01
    theta = angle_errors(config.control, "fixed_time_ppc", result.trajectory.t, result.trajectory.poses)
    assert np.max(np.abs(theta[after])) < 1e-9


def test_full_formulation_locates_the_same_arrivals(pentagon):
    kw = dict(duration_s=0.9, rtol=1e-7, atol=1e-9)  # every heading arrives by 0.85 s
    reduced = run_continuous(pentagon.control, formulation="reduced", **kw).exact
    full = run_continuous(pentagon.control, formulation="full", **kw).exact
    assert_allclose(full.heading_arrival_s, reduced.heading_arrival_s, atol=5e-3)
    assert_allclose(full.max_error, reduced.max_error, atol=1e-5)


def test_the_baseline_has_no_arrival_at_zero_in_continuous_time(section_v_runs):
    s = section_v_runs["distance_baseline"]["default"][1]
    assert s["heading_arrival_s"] == [None] * 5 and s["settling_bound_s"] is None
    assert s["violations"]["angle"] is None and s["violations"]["connectivity"] is True
