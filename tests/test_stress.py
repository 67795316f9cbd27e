"""fleet-stress: grid semantics, determinism, table schema, verdicts on the lab, bad input, and the
virtual-time vs real-time cross-check (one condition run both ways)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from conftest import LAB_CONFIG, REPO
from numpy.testing import assert_allclose

from emulator.link import NetworkParams
from fleet.cli.stress import main
from fleet.errors import ConfigError
from fleet.run import stress
from fleet.run.virtual import run_virtual

LAB = str(LAB_CONFIG)
REQUIRED = ("law", "latency_ms", "loss", "seed", "violation_ppc", "violation_collision",
            "violation_connectivity", "violation_angle", "worst_margin", "settling_time_s",
            "final_error_max", "delivery_ratio")
BOOLS = ("violation_ppc", "violation_collision", "violation_connectivity", "violation_angle", "violation_any")
# A small grid that holds at 0 ms and fails at 400 ms, 10 s per run (about 0.05 s each).
GRID = ["--latency-ms", "0,400", "--loss", "0,0.2", "--seeds", "2", "--duration", "10"]


#: Columns that measure the machine (wall time, controller compute), not the run.
TIMING_COLUMNS = ("compute_s", "control_compute_p99_ms", "over_budget")


def _without_compute(path) -> list[dict]:
    rows = json.loads(path.read_text())
    for row in rows:
        for column in TIMING_COLUMNS:
            row.pop(column)
    return rows


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    """The same grid run three times: twice with one job, once with two worker processes."""
    out = {}
    for name, jobs in (("a", "1"), ("b", "1"), ("c", "2")):
        folder = tmp_path_factory.mktemp(f"stress-{name}")
        figures = [] if name == "a" else ["--no-figures"]  # the figures are checked on a's
        assert main(["--config", LAB, *GRID, "--jobs", jobs, "--out", str(folder), "--quiet", *figures]) == 0
        out[name] = folder
    return out


# ------------------------------------------------------------------ pure pieces


def test_a_condition_sets_both_directions_and_jitter_defaults_to_zero():
    net = NetworkParams.from_config(stress.network_block(50, 0.1, 4))
    for link in (net.downlink, net.uplink):
        assert (link.delay_ms, link.jitter_ms, link.loss, link.loss_model) == (50.0, 0.0, 0.1, "random")
    assert net.seed == 4


def test_burst_gives_gilbert_elliott_with_r_one_over_l_and_the_loss_as_its_mean():
    net = NetworkParams.from_config(stress.network_block(20, 0.1, 0, burst=4))
    for link in (net.downlink, net.uplink):
        assert link.loss_model == "gilbert_elliott"
        assert_allclose(link.r, 0.25, rtol=1e-12)
        assert_allclose(link.mean_loss, 0.1, rtol=1e-12)


def test_a_profile_keeps_its_distribution_and_jitter_unless_given():
    net = NetworkParams.from_config(stress.network_block(60, 0.05, 0, jitter_ms=None, profile="wifi-congested"))
    assert (net.downlink.distribution, net.downlink.jitter_ms, net.downlink.delay_ms) == ("pareto", 25.0, 60.0)
    assert_allclose(net.downlink.r, 0.25)
    net = NetworkParams.from_config(stress.network_block(60, 0.05, 0, jitter_ms=3, profile="wifi-congested"))
    assert net.uplink.jitter_ms == 3.0


def test_grid_order_is_law_jitter_loss_latency_seed_with_seeds_from_zero():
    sweep = stress.Sweep(LAB, ("fixed_time_ppc",), (100, 0, 100), (0.2, 0), seeds=2)
    assert sweep.latencies_ms == (0.0, 100.0) and sweep.losses == (0.0, 0.2)
    got = [(c.loss, c.latency_ms, c.seed) for c in sweep.conditions()]
    assert got == [(0, 0, 0), (0, 0, 1), (0, 100, 0), (0, 100, 1),
                   (0.2, 0, 0), (0.2, 0, 1), (0.2, 100, 0), (0.2, 100, 1)]


@pytest.mark.parametrize("kwargs, flag", [
    ({"latencies_ms": (-1.0,)}, "--latency-ms"),
    ({"losses": (1.5,)}, "--loss"),
    ({"losses": ()}, "--loss"),
    ({"laws": ("nope",)}, "--law"),
    ({"seeds": 0}, "--seeds"),
    ({"burst": 0.5}, "--burst"),
])
def test_a_bad_sweep_names_its_flag(kwargs, flag):
    args = {"config_path": LAB, "laws": ("fixed_time_ppc",), "latencies_ms": (0.0,), "losses": (0.0,), **kwargs}
    with pytest.raises(ConfigError, match=f"^{flag}: "):
        stress.Sweep(**args)


def test_frontier_brackets_the_threshold_and_reports_a_non_monotone_response():
    def cell(lat, loss, bad, ppc_bad=0):
        return {"law": "L", "jitter_ms": 0.0, "loss": loss, "latency_ms": lat, "violation_rate": bad,
                "ppc_violation_rate": ppc_bad}

    cells = [cell(0, 0, 0), cell(50, 0, 0), cell(100, 0, 1, 1), cell(150, 0, 0),
             cell(0, 0.2, 0.5), cell(50, 0.2, 1, 0),
             cell(0, 0.4, 0), cell(50, 0.4, 0)]
    f = {e["loss"]: e for e in stress.frontier(cells)}
    assert (f[0]["holds_up_to_ms"], f[0]["first_violation_ms"], f[0]["clean_above_ms"]) == (50, 100, [150])
    assert (f[0.2]["holds_up_to_ms"], f[0.2]["first_violation_ms"]) == (None, 0)
    assert (f[0.2]["ppc_holds_up_to_ms"], f[0.2]["ppc_first_violation_ms"]) == (50, None)
    assert (f[0.4]["holds_up_to_ms"], f[0.4]["first_violation_ms"]) == (50, None)
    assert (f[0.2]["majority_holds_up_to_ms"], f[0.2]["majority_first_violation_ms"]) == (None, 0)
    assert f[0]["majority_holds_up_to_ms"] == 50


def test_law_variants_plug_in(monkeypatch):
    comp = stress.law_variant("fixed_time_ppc+compensation")
    assert comp.base == "fixed_time_ppc"
    config = stress._load(LAB).with_overrides(**comp.config_overrides(stress._load(LAB).raw))
    assert config.controller.latency_compensation.enabled
    with pytest.raises(ConfigError, match="^--law: expected one or more of"):
        stress.law_variant("fixed_time_ppc+later")
    monkeypatch.setitem(stress._LAWS, "fixed_time_ppc+test", stress.LawVariant("fixed_time_ppc+test", "fixed_time_ppc"))
    row, summary = stress.run_condition(LAB, stress.Condition("fixed_time_ppc+test", 0, 0, 0), 2.0)
    assert row["law"] == summary["law"] == "fixed_time_ppc+test"
    assert row["violation_any"] is False


def test_random_phases_come_from_the_seed_and_aligned_is_the_plain_sampled_run():
    cond = stress.Condition("fixed_time_ppc", 50, 0, 3)
    config = stress._load(LAB)
    starts, delay = cond.phases(config)
    assert starts == cond.phases(config)[0] and delay == cond.phases(config)[1]
    assert all(0 <= s < config.robot_model.report_period_s for s in starts.values()) and 0 <= delay < 0.1
    assert replace(cond, seed=4).phases(config) != (starts, delay)
    assert replace(cond, phase="aligned").phases(config) == ({}, None)
    # aligned = fleet-sim --mode sampled on the same network block
    _, summary = stress.run_condition(LAB, replace(cond, phase="aligned"), 3.0)
    plain = run_virtual(config.with_overrides(network=cond.network()), duration_s=3.0)
    assert summary["final_state"] == plain.trajectory.poses[-1].tolist()


# ------------------------------------------------------------------ verdicts on the lab


def test_a_clean_link_keeps_every_bound_on_the_lab_run():
    """configs/lab.yaml, AmigoBot limits, 65 s, perfect link: no violation, errors settle."""
    row, summary = stress.run_condition(LAB, stress.Condition("fixed_time_ppc", 0, 0, 0))
    assert summary["duration_s"] == pytest.approx(65.0, abs=0.2)
    assert not row["violation_any"] and row["worst_margin"] > 0.3
    assert row["final_error_max"] < 0.01 and row["delivery_ratio"] == 1.0
    assert row["delay_p99_ms"] == 0.0


def test_a_large_latency_violates_the_bounds():
    row, _ = stress.run_condition(LAB, stress.Condition("fixed_time_ppc", 400, 0, 0), 10.0)
    assert row["violation_ppc"] and row["worst_margin"] < 0
    assert_allclose(row["delay_p50_ms"], 400.0, atol=1e-6)


def test_a_run_that_never_starts_is_a_fault_row_that_counts_as_failing(tmp_path):
    row, summary = stress.run_condition(LAB, stress.Condition("fixed_time_ppc", 0, 1.0, 0), 5.0)
    assert summary is None and "startup_timeout_s" in row["fault"]
    assert row["violation_any"] is None
    assert stress.aggregate([row])[0]["violation_rate"] == 1.0
    stress.write_csv(tmp_path / "r.csv", [row])
    line = next(csv.DictReader((tmp_path / "r.csv").open()))
    assert line["violation_ppc"] == "" and line["fault"]


# ------------------------------------------------------------------ the command


@pytest.mark.process
def test_same_seeds_give_the_same_table_with_one_or_two_jobs(sweeps):
    a, b, c = (sweeps[k] / "results.json" for k in "abc")
    assert _without_compute(a) == _without_compute(b) == _without_compute(c)
    # byte-identical apart from the timing columns
    def strip(p):
        return "\n".join(line for line in p.read_text().splitlines()
                         if not any(f'"{c}"' in line for c in TIMING_COLUMNS))

    assert strip(a) == strip(b) == strip(c)
    rows = _without_compute(a)
    assert [(r["loss"], r["latency_ms"], r["seed"]) for r in rows] == [
        (0.0, 0.0, 0), (0.0, 0.0, 1), (0.0, 400.0, 0), (0.0, 400.0, 1),
        (0.2, 0.0, 0), (0.2, 0.0, 1), (0.2, 400.0, 0), (0.2, 400.0, 1)]


@pytest.mark.process
def test_csv_and_json_have_every_required_column_and_booleans_as_true_false(sweeps):
    with (sweeps["a"] / "results.csv").open() as f:
        reader = csv.DictReader(f)
        lines = list(reader)
    assert set(REQUIRED) <= set(reader.fieldnames) and len(lines) == 8
    for line in lines:
        assert all(line[k] in ("true", "false") for k in BOOLS)
        assert line["mode"] == "sampled" and line["fault"] == ""
        float(line["worst_margin"]), float(line["final_error_max"]), float(line["delivery_ratio"])
    rows = json.loads((sweeps["a"] / "results.json").read_text())
    for row in rows:
        assert set(REQUIRED) <= set(row)
        assert all(isinstance(row[k], bool) for k in BOOLS)
        assert isinstance(row["seed"], int) and isinstance(row["latency_ms"], float)
    assert {r["seed"] for r in rows} == {0, 1}
    by = {(r["latency_ms"], r["loss"], r["seed"]): r for r in rows}
    assert not by[0.0, 0.0, 0]["violation_any"] and by[400.0, 0.0, 0]["violation_any"]


@pytest.mark.process
def test_the_command_writes_figures_report_and_one_summary_per_run(sweeps):
    out = sweeps["a"]
    for name in ("heatmaps.png", "frontier.png", "report.md", "sweep.json"):
        assert (out / name).stat().st_size > 0
    assert len(list((out / "runs").glob("*.summary.json"))) == 8
    report = (out / "report.md").read_text()
    assert "## Frontier" in report and "| fixed_time_ppc | 0 | 0 | 0 | 400 |" in report
    front = json.loads((out / "sweep.json").read_text())["frontier"]
    assert {(f["loss"], f["holds_up_to_ms"], f["first_violation_ms"]) for f in front} >= {(0.0, 0.0, 400.0)}


@pytest.mark.parametrize("args", [
    ["--latency-ms=-5", "--loss", "0"],
    ["--latency-ms", "10", "--loss", "1.5"],
    ["--latency-ms", "", "--loss", "0"],
    ["--latency-ms", "10", "--loss", " , "],
    ["--latency-ms", "10", "--loss", "0", "--law", "fixed_time_ppc,nope"],
    ["--latency-ms", "10", "--loss", "0", "--law", "fixed_time_ppc+nope"],
    ["--latency-ms", "ten", "--loss", "0"],
    ["--latency-ms", "10", "--loss", "0", "--seeds", "0"],
    ["--latency-ms", "10", "--loss", "0.9", "--burst", "4"],
    ["--latency-ms", "10", "--loss", "0", "--profile", "wifi-bad"],
])
def test_bad_input_is_one_line_and_exit_2(args, tmp_path, capsys):
    assert main(["--config", LAB, *args, "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fleet-stress: error:") and "\n" not in err
    assert not (tmp_path / "o" / "results.csv").exists()


@pytest.mark.process
def test_bad_input_as_a_subprocess_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "fleet.cli.stress", "--config", LAB, "--latency-ms", "10",
                           "--loss", "2", "--out", str(tmp_path)],
                          check=False, capture_output=True, text=True, cwd=REPO,
                          env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "--loss" in proc.stderr and "Traceback" not in proc.stderr


# ------------------------------------------------------------------ virtual vs real time


@pytest.mark.process
def test_cross_check_virtual_and_real_time_agree_on_one_condition(tmp_path, monkeypatch):
    """20 ms one-way latency, no loss, 8 s, configs/lab.yaml, seed 0, run by fleet-stress in virtual
    time and with --realtime (the fleet-controller process and three robot-agents over Zenoh on
    loopback).

    Agreement required: the same verdict on each of the four bounds; the largest final |e_ij|
    within 0.02 m; the norm of the final error vector within 0.03 m; the worst margin within
    0.02; every command delivered in both; the real-time measured downlink delay (link emulation
    + Zenoh + scheduling) with its median in [20, 25] ms.

    Individual edges are not compared: at 8 s the errors are still converging (a few cm) and
    which edge carries them depends on where each robot's report cycle falls relative to the
    ticks -- set by the processes' start-up in real time, drawn from the seed in virtual time.
    Six real-time runs of this condition gave final errors of -0.025..+0.034 m on e12 and
    -0.041..+0.016 m on e23 (virtual: -0.011, -0.032), but largest |e_ij| 0.037..0.048 m
    (virtual 0.045), norms 0.049..0.072 m (virtual 0.057) and worst margins 0.422..0.427
    (virtual 0.427)."""
    common = ["--config", LAB, "--latency-ms", "20", "--loss", "0", "--seeds", "1", "--duration", "8",
              "--quiet", "--no-figures"]
    monkeypatch.chdir(tmp_path)  # relative --out folders (the controller runs inside runs/)
    assert main([*common, "--out", "virtual"]) == 0
    assert main([*common, "--realtime", "--out", "realtime"]) == 0
    (v,) = json.loads((tmp_path / "virtual" / "results.json").read_text())
    (r,) = json.loads((tmp_path / "realtime" / "results.json").read_text())
    assert (v["mode"], r["mode"]) == ("sampled", "realtime") and r["fault"] == ""
    for key in BOOLS:
        assert v[key] == r[key], key
    assert not v["violation_any"]
    name = "fixed_time_ppc-lat20-loss0-seed0.summary.json"
    sv = json.loads((tmp_path / "virtual" / "runs" / name).read_text())
    sr = json.loads((tmp_path / "realtime" / "runs" / name).read_text())
    assert_allclose(r["final_error_max"], v["final_error_max"], atol=0.02)
    assert_allclose(np.linalg.norm(sr["final_error"]), np.linalg.norm(sv["final_error"]), atol=0.03)
    assert_allclose(r["worst_margin"], v["worst_margin"], atol=0.02)
    assert v["delivery_ratio"] == 1.0 and r["delivery_ratio"] == 1.0
    assert 20.0 <= r["delay_p50_ms"] <= 25.0 and v["delay_p50_ms"] == pytest.approx(20.0, abs=1e-6)
    assert (tmp_path / "realtime" / "runs" / name.replace(".summary.json", ".mcap")).exists()
