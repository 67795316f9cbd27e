"""Section V in continuous time, the sampled lab run, and the fleet-sim command."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO

from fleet.config import load_config
from fleet.log.summary import summarize
from fleet.run.continuous import run_continuous
from fleet.run.virtual import run_virtual

SUMMARY_KEYS = {
    "name", "law", "mode", "duration_s", "robots", "edges", "initial_angle_errors", "max_error",
    "min_error", "final_error", "safety_bounds", "violations", "final_state", "settling_time_s", "compute_s",
}


@pytest.fixture(scope="module")
def pentagon():
    return load_config("configs/pentagon.yaml")


@pytest.fixture(scope="module")
def section_v(pentagon):
    runs = {}
    for law in ("fixed_time_ppc", "distance_baseline"):
        result = run_continuous(pentagon.control, pentagon.duration_s, law)
        assert result.status == 0
        runs[law] = summarize(pentagon.control, pentagon.name, law, "continuous", result.trajectory, result.compute_s,
                              exact=result.exact)
    return runs


def test_section_v_paper_law_keeps_every_error_inside_its_bounds(section_v):
    s = section_v["fixed_time_ppc"]
    assert s["violations"] == {"ppc": False, "collision": False, "connectivity": False, "angle": False}
    assert all(lo < mn and mx < up for lo, mn, mx, up in zip(
        s["safety_bounds"]["lower"], s["min_error"], s["max_error"], s["safety_bounds"]["upper"]))
    assert max(abs(e) for e in s["final_error"]) < 1e-3


def test_section_v_baseline_e12_leaves_its_upper_safety_bound(section_v):
    s = section_v["distance_baseline"]
    k = s["edges"].index([1, 2])
    assert s["max_error"][k] > s["safety_bounds"]["upper"][k]  # Fig. 3(b)
    assert s["violations"]["connectivity"]


def test_extremes_include_the_microsecond_transient(pentagon):
    """The robots move in microseconds at the start: the integration steps resolve it."""
    result = run_continuous(pentagon.control, 0.01, "fixed_time_ppc")
    t = result.trajectory.t
    assert np.count_nonzero(t < 1e-4) >= 10
    # every sample stays inside the barrier's domain (the guard rejected trial steps outside it)
    s = summarize(pentagon.control, pentagon.name, "fixed_time_ppc", "continuous", result.trajectory, result.compute_s)
    assert not s["violations"]["ppc"]


@pytest.mark.parametrize("law", ["fixed_time_ppc", "distance_baseline"])
def test_reduced_and_full_formulations_agree(pentagon, law):
    """The reduced loop (p, theta~) and the full loop (x, y, theta driven by w of eq. 32) are the same
    dynamics: this ties the chain-rule theta_id-dot and w to the angle-error ODE of eq. (35)."""
    kw = dict(duration_s=1.0, method="DOP853", rtol=1e-8, atol=1e-10)
    reduced = run_continuous(pentagon.control, law_name=law, formulation="reduced", **kw).trajectory.poses[-1]
    full = run_continuous(pentagon.control, law_name=law, formulation="full", **kw).trajectory.poses[-1]
    np.testing.assert_allclose(reduced[:, :2], full[:, :2], atol=1e-5)
    np.testing.assert_allclose(np.angle(np.exp(1j * (reduced[:, 2] - full[:, 2]))), 0.0, atol=1e-5)


def test_sampled_lab_run_holds_its_bounds_with_amigobot_limits():
    config = load_config("configs/lab.yaml")
    result = run_virtual(config)
    s = summarize(config.control, config.name, "fixed_time_ppc", "sampled", result.trajectory, result.compute_s)
    assert not any(s["violations"].values())
    assert max(abs(e) for e in s["final_error"]) < 0.02
    assert result.ticks == 650  # round(65 s x 10 Hz), as in real time
    assert 0.97 < result.delivery_ratio < 1.0  # 1% configured loss


def test_sampled_run_is_deterministic():
    config = load_config("configs/lab.yaml")
    a = run_virtual(config, duration_s=5.0)
    b = run_virtual(config, duration_s=5.0)
    assert np.array_equal(a.trajectory.poses, b.trajectory.poses)
    other = config.with_overrides(network={**config.raw["network"], "seed": 2})
    c = run_virtual(other, duration_s=5.0)
    assert not np.array_equal(a.trajectory.poses, c.trajectory.poses)


@pytest.mark.process
def test_fleet_sim_writes_summary_and_figures(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli.sim", "--config", "configs/lab.yaml", "--mode", "sampled",
         "--duration", "5", "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["mode"] == "sampled" and summary["robots"] == [1, 2, 3]
    assert summary["edges"] == [[1, 2], [1, 3], [2, 3]]
    assert set(summary["violations"]) == {"ppc", "collision", "connectivity", "angle"}
    assert len(summary["final_state"]) == 3 and all(len(p) == 3 for p in summary["final_state"])
    assert json.loads(proc.stdout)["name"] == "lab-triangle"
    for name in ("trajectories.png", "distance_errors.png", "angle_errors.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.process
def test_fleet_sim_figures_that_cannot_be_written_end_the_command_with_why(tmp_path, monkeypatch, capsys):
    """The figures are drawn by a child process; one that fails makes fleet-sim exit 3 with the
    reason, after the summary is written."""
    from fleet.cli import sim
    from fleet.log import figures

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(figures, "write_run_figures", full_disk)  # before the fork: the child has it
    out = tmp_path / "run"
    code = sim.main(["--config", "configs/lab.yaml", "--duration", "2", "--quiet", "--out", str(out)])
    assert code == 3 and "figures: No space left on device" in capsys.readouterr().err
    assert (out / "summary.json").exists() and not (out / "trajectories.png").exists()


@pytest.mark.process
def test_fleet_sim_compares_laws_side_by_side(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli.sim", "--config", "configs/pentagon.yaml", "--duration", "2",
         "--law", "fixed_time_ppc,distance_baseline", "--out", str(tmp_path), "--quiet"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    for law in ("fixed_time_ppc", "distance_baseline"):
        assert json.loads((tmp_path / law / "summary.json").read_text())["law"] == law
    assert (tmp_path / "comparison_distance_errors.png").exists()


@pytest.mark.parametrize(
    "args, match",
    [
        (["--config", "missing.yaml"], "missing.yaml: file not found"),
        (["--config", "configs/lab.yaml", "--law", "pid"], "--law: expected"),
        (["--config", "configs/lab.yaml", "--duration", "-1"], "--duration"),
        (["--config", "configs/lab.yaml", "--mode", "fast"], "invalid choice"),
    ],
)
@pytest.mark.process
def test_fleet_sim_bad_usage_exits_2_with_one_line(args, match):
    proc = subprocess.run([sys.executable, "-m", "fleet.cli.sim", *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and match in lines[0]
    assert "Traceback" not in proc.stderr


def test_over_budget_follows_the_controllers_compute_and_leaves_the_run_alone(monkeypatch):
    """A controller that needs 60 ms a tick at 10 Hz is over budget (half the period); the flag
    is a verdict on the real loop and changes nothing in the virtual run."""
    import itertools

    from fleet.run import loop as loop_module
    from fleet.run import stress

    config = load_config(REPO / "configs" / "lab.yaml")
    fast = run_virtual(config, duration_s=3.0)
    calls = itertools.count()
    monkeypatch.setattr(loop_module.time, "perf_counter", lambda: 0.06 * next(calls))  # 60 ms per call
    slow = run_virtual(config, duration_s=3.0)
    assert fast.summary()["over_budget"] is False
    assert slow.summary()["over_budget"] is True
    assert slow.summary()["control_compute_s"]["p99"] == pytest.approx(0.06)
    np.testing.assert_array_equal(slow.trajectory.poses, fast.trajectory.poses)
    row, _ = stress.run_condition(str(REPO / "configs" / "lab.yaml"), stress.Condition("fixed_time_ppc", 0, 0, 0), 2.0)
    assert row["over_budget"] is True and row["control_compute_p99_ms"] == pytest.approx(60.0)
    assert "1 of 1 runs over the compute budget" in stress._budget_line([row], config.rate_hz)
