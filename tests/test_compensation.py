"""Latency compensation and the safety layer (issue 9): identity on a perfect link, exact
prediction, the delay estimator against the link model's own delays, the bounds held where the
paper's law breaks, configuration errors, the safety layer, and the fleet-stress variant."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import LAB_CONFIG
from numpy.testing import assert_allclose

from emulator import firmware as fw
from emulator.firmware import FirmwareParams
from fleet.config import load_config, parse_config
from fleet.control.compensation import (
    COMPENSATED,
    CommandHistory,
    CompensationParams,
    DelayEstimators,
    SentCommand,
    compensation_overrides,
    firmware_state_of,
    predict_state,
    predictor_params,
)
from fleet.control.safety import SafetyParams, safety_scale
from fleet.errors import ConfigError
from fleet.log.summary import summarize
from fleet.net import wire
from fleet.run.core import ControllerCore
from fleet.run.virtual import run_virtual


@pytest.fixture(scope="module")
def lab():
    return load_config(LAB_CONFIG)


def _with(config, network=None, controller=None):
    raw = dict(config.raw)
    if network is None:
        raw.pop("network", None)
    else:
        raw["network"] = network
    if controller:
        raw["controller"] = {**dict(raw.get("controller") or {}), **controller}
    return parse_config(raw)


def _link(delay_ms, jitter_ms=0.0, loss=0.0, seed=1):
    one = {"delay_ms": delay_ms, "jitter_ms": jitter_ms, "loss": loss}
    return {"downlink": dict(one), "uplink": dict(one), "seed": seed}


ON = {"latency_compensation": {"enabled": True}}


# ------------------------------------------------------------------ identity and exactness


def test_compensation_is_the_identity_on_a_perfect_link(lab):
    """No latency at all: a perfect link and states fresh at every tick (the controller's ticks on
    the agents' report cycle, start_delay_s=0). With the default start rule the states are half a
    period old even on a perfect link, and predicting across that age is compensation's job."""
    ticks = []
    off = run_virtual(_with(lab), duration_s=20.0, start_delay_s=0.0)
    on = run_virtual(_with(lab, controller=ON), duration_s=20.0, start_delay_s=0.0,
                     on_tick=lambda r: ticks.append(r.out))
    assert_allclose(on.trajectory.poses, off.trajectory.poses, rtol=0, atol=1e-9)
    assert all(out.compensation is not None for out in ticks)
    assert max(float(np.max(np.abs(out.compensation.horizon_s))) for out in ticks) == 0.0
    assert max(float(np.max(np.abs(out.compensation.downlink_s))) for out in ticks) == 0.0


def test_off_by_default_and_no_compensation_info(lab):
    assert not lab.controller.latency_compensation.enabled and not lab.controller.safety.enabled
    core = ControllerCore(lab.control)
    assert core.estimators is None and core.history is None


def test_prediction_equals_the_true_pose_when_the_command_lands(lab):
    """300 ms each way, constant: the pose predicted for t + delta is the robot's true pose then.

    Ticks on the report cycle (start_delay_s=0) put each landing time on a ground-truth sample,
    so the truth is read exactly instead of interpolated linearly across a 100 ms arc."""
    config = _with(lab, network=_link(300.0), controller=ON)
    outs = []
    result = run_virtual(config, duration_s=12.0, start_delay_s=0.0, on_tick=lambda r: outs.append((r.t_run, r.out)))
    tr = result.trajectory
    errors = []
    for t, out in outs:
        if t < 1.0:
            continue
        c = out.compensation
        for k in range(config.n):
            when = t + c.downlink_s[k]  # run time at which the command lands (shared clock)
            if when > tr.t[-1]:
                continue
            truth = [np.interp(when, tr.t, tr.poses[:, k, i]) for i in range(2)]
            errors.append(math.hypot(c.predicted[k, 0] - truth[0], c.predicted[k, 1] - truth[1]))
    assert max(errors) < 1e-6


def test_predict_state_runs_the_firmware_through_the_pending_commands():
    params = predictor_params(FirmwareParams.amigobot())
    s = fw.initial_state([0.0, 0.0, 0.0], 0.0)
    s, _ = fw.receive_command(params, s, 0.0, 1, 0.3, 0.5)
    s = fw.advance(params, s, 0.4)
    state = wire.State(4, 0.4, s.x, s.y, s.theta, s.v, s.w, 1, False)
    sent = [SentCommand(2, 0.25, 0.1, -0.4), SentCommand(3, 0.35, 0.2, 0.0)]
    delta = 0.1  # command 2 was due at 0.35, before the report, but is not in it: lost
    start = firmware_state_of(state, SentCommand(1, 0.0, 0.3, 0.5), params)
    end, lost = predict_state(params, start, sent, delta, 0.6, lost_tol=0.01)
    assert lost == 1  # due 50 ms before the report's stamp and not in it
    # by hand: command 3 lands at 0.45
    ref, _ = fw.receive_command(params, s, 0.45, 3, 0.2, 0.0)
    ref = fw.advance(params, ref, 0.6)
    assert_allclose([end.x, end.y, end.theta, end.v, end.w], [ref.x, ref.y, ref.theta, ref.v, ref.w], atol=1e-12)
    # at or before the stamp: nothing is propagated
    same, _ = predict_state(params, start, sent, delta, 0.4, 0.01)
    assert same is start


# ------------------------------------------------------------------ the delay estimator


def test_a_single_report_window_gives_the_exact_landing_time():
    params = FirmwareParams.amigobot()
    est = DelayEstimators(1, params, CompensationParams(enabled=True))
    history = CommandHistory(1)
    history.record(np.array([1]), 0.0, np.array([0.3]), np.array([1.0]))
    history.record(np.array([2]), 0.1, np.array([0.1]), np.array([-1.0]))
    s = fw.initial_state([0.0, 0.0, 0.0], 0.0)
    s, _ = fw.receive_command(params, s, 0.037, 1, 0.3, 1.0)  # command 1 took 37 ms
    s = fw.advance(params, s, 0.2)
    est.on_state(0, 0.25, wire.State(0, 0.2, s.x, s.y, s.theta, s.v, s.w, 1, False), history)
    s, _ = fw.receive_command(params, s, 0.1 + 0.163, 2, 0.1, -1.0)  # command 2 took 163 ms
    s = fw.advance(params, s, 0.3)
    est.on_state(0, 0.35, wire.State(1, 0.3, s.x, s.y, s.theta, s.v, s.w, 2, False), history)
    assert est.queued == 1 and est.samples[0] == 0  # fitted by solve(), after the tick
    assert est.solve() == 1
    assert est.samples[0] == 1
    assert est.downlink_s()[0] == pytest.approx(0.163, abs=1e-6)
    assert est.uplink_s()[0] == pytest.approx(0.05)


def test_pairs_fitted_together_give_each_its_own_sample():
    """The vectorised fit of many report pairs gives each pair the sample it gives alone (the
    last pair gives none: the old scalar search rejected it too, its fit is not sharp)."""
    params = FirmwareParams.amigobot()
    delays = [0.112, 0.137, 0.163, 0.191]  # command 2 (sent at 0.1) lands between the reports at 0.2 and 0.3
    n = len(delays)
    together = DelayEstimators(n, params, CompensationParams(enabled=True))
    alone = [DelayEstimators(1, params, CompensationParams(enabled=True)) for _ in range(n)]
    history = CommandHistory(n)
    history.record(np.full(n, 1), 0.0, np.full(n, 0.3), np.full(n, 1.0))
    history.record(np.full(n, 2), 0.1, np.linspace(0.05, 0.2, n), np.linspace(-1.0, 0.5, n))
    for k, d in enumerate(delays):
        one = CommandHistory(1)
        one.record(np.array([1]), 0.0, np.array([0.3]), np.array([1.0]))
        one.record(np.array([2]), 0.1, history.v[2 % history.keep, k:k + 1], history.w[2 % history.keep, k:k + 1])
        s = fw.initial_state([0.1 * k, 0.0, 0.0], 0.0)
        s, _ = fw.receive_command(params, s, 0.02, 1, 0.3, 1.0)
        s = fw.advance(params, s, 0.2)
        first = wire.State(0, 0.2, s.x, s.y, s.theta, s.v, s.w, 1, False)
        s, _ = fw.receive_command(params, s, 0.1 + d, 2, float(one.v[2, 0]), float(one.w[2, 0]))
        s = fw.advance(params, s, 0.3)
        second = wire.State(1, 0.3, s.x, s.y, s.theta, s.v, s.w, 2, False)
        for est, hist, row in ((together, history, k), (alone[k], one, 0)):
            est.on_state(row, 0.25, first, hist)
            est.on_state(row, 0.35, second, hist)
    assert together.solve() == 3 and [a.solve() for a in alone] == [1, 1, 1, 0]
    assert together.samples.tolist() == [1, 1, 1, 0]
    assert_allclose(together.downlink_s(), [a.downlink_s()[0] for a in alone], rtol=0, atol=1e-12)
    assert_allclose(together.downlink_s()[:3], delays[:3], rtol=0, atol=1e-6)
    assert together.downlink_s()[3] == together.uplink_s()[3]  # no sample yet: the uplink estimate


def test_a_large_fleet_fits_each_robots_pairs_at_most_every_n_over_the_budget_seconds():
    """Reports 0.1 s apart, each with one new command: a fleet of 3 queues every pair, one of
    100 every other (100 / 500 fits a second = 0.2 s), one of 1,000 one in 20."""
    params = FirmwareParams.amigobot()
    assert DelayEstimators.MAX_PAIRS_PER_S == 500.0
    for n, expected in ((3, 10), (100, 5), (1000, 1)):
        est = DelayEstimators(n, params, CompensationParams(enabled=True))
        history = CommandHistory(n)
        queued = 0
        for k in range(11):  # reports at 0.0 .. 1.0 s reflecting commands 1 .. 11
            history.record(np.full(n, k + 1), 0.1 * k - 0.05, np.full(n, 0.1), np.zeros(n))
            before = est.queued
            est.on_state(0, 0.1 * k + 0.01, wire.State(k, 0.1 * k, 0.0, 0.0, 0.0, 0.1, 0.0, k + 1, False), history)
            queued += est.queued - before
        assert queued == expected, (n, queued)


def _estimates(config, duration):
    """Run with compensation; return (last tick's CompensationInfo, true down/up delays per robot [s])."""
    outs = []
    result = run_virtual(config, duration_s=duration, on_tick=lambda r: outs.append(r.out.compensation))
    down = {rid: 1e-3 * np.asarray(d) for rid, d in result.delays_ms.items()}
    up = {rid: np.asarray(acc.state_link_delays.values) for rid, acc in result.digest.links.items()}
    return outs[-1], down, up


def test_delay_estimator_tracks_a_jittery_link_within_10_ms(lab):
    config = _with(lab, network=_link(50.0, 10.0, seed=3), controller=ON)
    info, down, up = _estimates(config, 30.0)
    for k, rid in enumerate(config.robot_ids):
        assert abs(info.downlink_s[k] - down[rid].mean()) < 0.010
        assert abs(info.uplink_s[k] - up[rid].mean()) < 0.010
        assert abs(info.downlink_s[k] + info.uplink_s[k] - 0.100) < 0.010  # the round trip


def test_delay_estimator_is_exact_on_a_constant_link(lab):
    config = _with(lab, network=_link(200.0), controller=ON)
    info, _, _ = _estimates(config, 10.0)
    assert_allclose(info.downlink_s, 0.2, atol=1e-6)
    assert_allclose(info.uplink_s, 0.2, atol=1e-9)


# ------------------------------------------------------------------ what it is for


def test_compensation_holds_the_bounds_where_the_paper_law_breaks(lab):
    """300 ms one way with AmigoBot ramps: the published law leaves its bounds within seconds."""
    verdicts = {}
    for name, controller in (("paper", None), ("compensated", ON)):
        config = _with(lab, network=_link(300.0, loss=0.1), controller=controller)
        result = run_virtual(config, duration_s=12.0)
        summary = summarize(config.control, config.name, "fixed_time_ppc", "sampled", result.trajectory, result.compute_s)
        verdicts[name] = summary
    assert any(verdicts["paper"]["violations"].values())
    assert not any(verdicts["compensated"]["violations"].values())
    assert verdicts["compensated"]["worst_margin"] > 0.1


# ------------------------------------------------------------------ configuration


def test_configuration_keys_and_field_paths(lab):
    on = _with(lab, controller={"latency_compensation": {"enabled": True, "window": 9, "fixed_downlink_ms": 20},
                                "safety": {"enabled": True, "margin": 0.3}})
    lc, sf = on.controller.latency_compensation, on.controller.safety
    assert (lc.enabled, lc.window, lc.fixed_downlink_ms, sf.enabled, sf.margin) == (True, 9, 20.0, True, 0.3)
    assert _with(lab, controller={"latency_compensation": True}).controller.latency_compensation.enabled
    cases = [
        ({"latency_compensation": {"enabled": "yes"}}, "controller.latency_compensation.enabled"),
        ({"latency_compensation": {"window": 0}}, "controller.latency_compensation.window"),
        ({"latency_compensation": {"max_horizon_s": -1}}, "controller.latency_compensation.max_horizon_s"),
        ({"latency_compensation": {"windw": 3}}, "controller.latency_compensation.windw"),
        ({"latency_compensation": [1]}, "controller.latency_compensation"),
        ({"safety": {"margin": 1.5}}, "controller.safety.margin"),
        ({"safety": {"margn": 0.1}}, "controller.safety.margn"),
    ]
    for controller, path in cases:
        with pytest.raises(ConfigError, match=path.replace(".", r"\.")) as info:
            _with(lab, controller=controller)
        assert info.value.path == path


def test_the_stress_variant_switches_compensation_on_and_keeps_tunables(lab):
    raw = {**dict(lab.raw), "controller": {**dict(lab.raw["controller"]),
                                           "latency_compensation": {"window": 7}}}
    config = parse_config({**raw, **compensation_overrides(raw)})
    assert config.controller.latency_compensation.enabled
    assert config.controller.latency_compensation.window == 7
    assert config.controller.law == "fixed_time_ppc"


# ------------------------------------------------------------------ the safety layer


def test_safety_slows_only_robots_driving_an_edge_into_its_bound():
    params = SafetyParams(enabled=True, margin=0.2)
    edges = np.array([[0, 1]])
    poses = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # robot 0 heads +x, away from robot 1
    v = np.array([0.2, 0.2])  # both forward: 0 moves apart, 1 moves toward 0
    near_upper = safety_scale(params, edges, poses, v, z=np.array([0.5]), edge_margin=np.array([0.05]))
    assert_allclose(near_upper.scale, [0.25, 1.0])  # 0.05 / 0.2 for the robot pulling apart
    assert near_upper.guarded.tolist() == [True] and near_upper.active
    near_lower = safety_scale(params, edges, poses, v, z=np.array([-0.5]), edge_margin=np.array([0.1]))
    assert_allclose(near_lower.scale, [1.0, 0.5])
    clear = safety_scale(params, edges, poses, v, z=np.array([0.5]), edge_margin=np.array([0.6]))
    assert_allclose(clear.scale, [1.0, 1.0])
    assert not clear.active and not clear.guarded.any()
    beyond = safety_scale(SafetyParams(enabled=True, reverse=0.5), edges, poses, v, np.array([0.5]),
                          np.array([-1.0]))
    assert_allclose(beyond.scale, [-0.5, 1.0])  # past the bound: backs away, at most half speed


def test_safety_interventions_are_reported_per_tick(lab):
    config = _with(lab, network=_link(300.0), controller={"safety": {"enabled": True, "margin": 0.95}})
    outs = []
    run_virtual(config, duration_s=3.0, on_tick=lambda r: outs.append(r.out))
    assert all(out.safety is not None and out.compensation is None for out in outs)
    active = [out for out in outs if out.safety.active]
    assert active, "a 0.95 threshold guards every edge off its desired distance"
    for out in active:
        assert np.all(np.abs(out.v) <= np.abs(out.law.v) + 1e-12)


# ------------------------------------------------------------------ fleet-stress, side by side


def test_fleet_stress_runs_both_laws_and_draws_both_frontiers(tmp_path, monkeypatch):
    import matplotlib.figure

    from fleet.cli.stress import main

    legends = {}
    save = matplotlib.figure.Figure.savefig

    def spy(fig, path, *args, **kwargs):
        legends[str(path).rsplit("/", 1)[-1]] = [t.get_text() for ax in fig.axes if ax.get_legend()
                                                 for t in ax.get_legend().get_texts()]
        return save(fig, path, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    out = tmp_path / "sweep"
    assert main(["--config", str(LAB_CONFIG), "--law", f"fixed_time_ppc,{COMPENSATED}", "--latency-ms", "0,300",
                 "--loss", "0.1", "--seeds", "1", "--duration", "12", "--jobs", "1", "--out", str(out),
                 "--quiet"]) == 0
    rows = __import__("json").loads((out / "results.json").read_text())
    by_law = {(r["law"], r["latency_ms"]): r for r in rows}
    assert {law for law, _ in by_law} == {"fixed_time_ppc", COMPENSATED}
    assert by_law["fixed_time_ppc", 300.0]["violation_any"]
    assert not by_law[COMPENSATED, 300.0]["violation_any"]
    labels = " | ".join(legends["frontier.png"])
    assert "fixed_time_ppc:" in labels and f"{COMPENSATED}:" in labels
    assert (out / "frontier.png").stat().st_size > 0


def test_a_tick_prepared_ahead_predicts_what_it_would_at_the_tick(lab):
    """A real-time loop has the prediction made a few ms before the tick, then replays only
    the robots whose state came after: the tick's prediction is the one made at the tick."""
    config = _with(lab, controller=ON)
    rng = np.random.default_rng(5)
    ids = config.robot_ids
    poses = np.asarray(config.control.initial_poses, float)

    def state(seq, k, stamp, cmd_seq):
        x, y, th = poses[k] + rng.normal(0.0, 0.01, 3)
        return wire.State(seq, stamp, x, y, th, 0.1 + 0.01 * k, 0.05, cmd_seq, False, None)

    def drive(prepare: bool):
        core = ControllerCore(config.control)
        core.start(0.0)
        out = []
        for tick in range(1, 8):
            t = 0.1 * tick
            for k, rid in enumerate(ids):  # the reports of the period, 60-90 ms old
                core.on_state(t - 0.05, rid, b"", states[(tick, k, 0)])
            if prepare:
                core.prepare(t)
            late = tick % len(ids)  # one robot's next report comes between the prepare and the tick
            core.on_state(t - 0.002, ids[late], b"", states[(tick, late, 1)])
            info = core.predict(t)
            core.encode(t, core.controller.compute(info.t_law, info.predicted))
            out.append(info)
        return out

    states = {}
    for tick in range(1, 8):
        for k in range(len(ids)):
            states[(tick, k, 0)] = state(2 * tick, k, 0.1 * tick - 0.09, tick - 2)
            states[(tick, k, 1)] = state(2 * tick + 1, k, 0.1 * tick - 0.06, tick - 1)
    plain, ahead = drive(False), drive(True)
    for a, b in zip(plain, ahead):
        assert a.predicted.tobytes() == b.predicted.tobytes()
        assert a.horizon_s.tobytes() == b.horizon_s.tobytes()
        assert (a.presumed_lost == b.presumed_lost).all() and a.t_law == b.t_law
    moved = np.array([a.horizon_s for a in plain])
    assert (moved > 0).all()  # every robot was propagated, so the comparison saw real replays
    # and a prediction made ahead is the one used when nothing came after it
    core = ControllerCore(config.control)
    core.start(0.0)
    for k, rid in enumerate(ids):
        core.on_state(0.05, rid, b"", states[(1, k, 0)])
    core.prepare(0.1)
    first = core._ahead
    assert first is not None and core.predict(0.1) is not None and core._ahead[1] is first[1]
