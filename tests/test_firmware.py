"""AmigoBot firmware model: limits, ramps, watchdog, sequencing, e-stop, integration accuracy."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from numpy.testing import assert_allclose

from emulator import firmware as fw
from emulator.angles import wrap_angle
from emulator.firmware import (
    FirmwareParams,
    advance,
    estop,
    initial_state,
    receive_command,
    report,
    truth,
)
from emulator.seeding import ODOMETRY, make_rng
from fleet.errors import ConfigError

AMIGO = FirmwareParams()
NO_WD = replace(AMIGO, watchdog_s=math.inf)


def start(params=NO_WD, pose=(0.0, 0.0, 0.0), t=0.0, v=0.0, w=0.0):
    s = initial_state(pose, t)
    s, outcome = receive_command(params, s, t, 0, v, w)
    assert outcome == "executed"
    return s


# ---------------------------------------------------------------- parameters


def test_defaults_are_amigobot():
    assert AMIGO.v_max == 0.75
    assert_allclose(AMIGO.w_max, math.radians(300), rtol=0, atol=1e-15)
    assert (AMIGO.accel_v, AMIGO.decel_v, AMIGO.accel_w, AMIGO.decel_w) == (0.3, 0.75, 0.87, 2.5)
    assert AMIGO.watchdog_s == 2.0 and AMIGO.report_period_s == 0.1
    assert AMIGO.limited and not AMIGO.noisy


def test_from_config_names_and_overrides():
    assert FirmwareParams.from_config("amigobot") == AMIGO
    ideal = FirmwareParams.from_config("ideal")
    assert not ideal.limited and ideal.watchdog_s == 2.0 and not ideal.noisy
    p = FirmwareParams.from_config({"v_max": 0.5, "accel_w": math.inf})
    assert p.v_max == 0.5 and p.accel_w == math.inf and p.decel_v == 0.75
    assert FirmwareParams.from_config({"base": "ideal", "v_max": 1}).v_max == 1.0


@pytest.mark.parametrize(
    "value, match",
    [
        ({"vmax": 1.0}, r"robot_model\.vmax: unknown key; did you mean 'v_max'"),
        ("amigo", r"did you mean 'amigobot'"),
        ({"v_max": -1}, r"robot_model\.v_max: must be > 0"),
        ({"v_max": 0}, r"robot_model\.v_max: must be > 0"),
        ({"odom_noise_v": -0.1}, r"odom_noise_v: must be >= 0"),
        ({"accel_v": float("nan")}, r"accel_v: must not be NaN"),
        ({"report_period_s": math.inf}, r"report_period_s: must be finite"),
        ({"odom_noise_w": math.inf}, r"odom_noise_w: must be finite"),
        ({"v_max": -math.inf}, r"v_max: must be finite"),
        ({"v_max": True}, r"v_max: must be a number"),
        ({"v_max": "1"}, r"v_max: must be a number"),
        (3, r"robot_model: must be 'amigobot', 'ideal' or a mapping"),
        ({"base": "fast"}, r"robot_model\.base"),
    ],
)
def test_from_config_rejects(value, match):
    with pytest.raises(ConfigError, match=match):
        FirmwareParams.from_config(value)


def test_error_path_follows_caller():
    with pytest.raises(ConfigError, match=r"^robots\.2\.model\.w_max"):
        FirmwareParams.from_config({"w_max": -2}, path="robots.2.model")


# ---------------------------------------------------------------- limits and ramps


def test_clamping_translational_and_rotational():
    s = start(v=2.0, w=-20.0)
    assert s.target_v == 0.75
    assert_allclose(s.target_w, -math.radians(300), rtol=0, atol=1e-12)
    s = advance(NO_WD, s, 10.0)
    assert s.v == 0.75
    assert_allclose(s.w, -math.radians(300), rtol=0, atol=1e-12)
    assert report(s)["v"] == 0.75


def test_translational_ramp_timing():
    s = start(v=0.3)
    assert_allclose(advance(NO_WD, s, 0.5).v, 0.15, rtol=0, atol=1e-12)
    assert_allclose(advance(NO_WD, s, 0.999).v, 0.2997, rtol=0, atol=1e-12)
    assert advance(NO_WD, s, 1.0).v == 0.3  # 0 -> 0.3 m/s at 0.3 m/s^2: exactly 1 s
    s = advance(NO_WD, s, 3.0)
    s, _ = receive_command(NO_WD, s, 3.0, 1, 0.0, 0.0)
    assert_allclose(advance(NO_WD, s, 3.2).v, 0.15, rtol=0, atol=1e-12)
    assert advance(NO_WD, s, 3.4).v == 0.0  # 0.3 -> 0 at 0.75 m/s^2: 0.4 s
    assert advance(NO_WD, s, 3.399).v > 0.0
    # distance over the ramps: 0.15 m up, 0.3 m/s * 2 s, 0.06 m down
    assert_allclose(advance(NO_WD, s, 5.0).x, 0.15 + 0.6 + 0.06, rtol=0, atol=1e-12)


def test_translational_sign_change_decelerates_then_accelerates():
    s = advance(NO_WD, start(v=0.3), 2.0)
    s, _ = receive_command(NO_WD, s, 2.0, 1, -0.3, 0.0)
    assert_allclose(advance(NO_WD, s, 2.4).v, 0.0, rtol=0, atol=1e-12)  # decel 0.4 s
    assert_allclose(advance(NO_WD, s, 2.9).v, -0.15, rtol=0, atol=1e-12)  # then accel
    assert_allclose(advance(NO_WD, s, 3.4).v, -0.3, rtol=0, atol=1e-12)


def test_rotational_ramps():
    s = start(w=1.0)
    assert_allclose(advance(NO_WD, s, 0.5).w, 0.435, rtol=0, atol=1e-12)
    assert advance(NO_WD, s, 1.0 / 0.87).w == 1.0
    s = advance(NO_WD, s, 3.0)
    assert_allclose(s.theta, 0.5 / 0.87 + (3.0 - 1.0 / 0.87), rtol=0, atol=1e-12)
    s, _ = receive_command(NO_WD, s, 3.0, 1, 0.0, -1.0)
    assert_allclose(advance(NO_WD, s, 3.2).w, 0.5, rtol=0, atol=1e-12)  # decel 2.5 rad/s^2
    assert_allclose(advance(NO_WD, s, 3.4).w, 0.0, rtol=0, atol=1e-12)
    assert_allclose(advance(NO_WD, s, 3.4 + 0.5 / 0.87).w, -0.5, rtol=0, atol=1e-12)
    assert advance(NO_WD, s, 3.4 + 1.0 / 0.87 + 1e-9).w == -1.0


def test_ideal_model_jumps_instantly():
    ideal = FirmwareParams.ideal()
    s = initial_state((1.0, 2.0, 0.0), 5.0)
    s, outcome = receive_command(ideal, s, 5.0, 0, 2.0, 0.5)
    assert outcome == "executed" and (s.v, s.w) == (2.0, 0.5)
    s = advance(ideal, s, 6.0)
    r = 2.0 / 0.5
    assert_allclose([s.x, s.y, s.theta], [1.0 + r * math.sin(0.5), 2.0 + r * (1 - math.cos(0.5)), 0.5],
                    rtol=0, atol=1e-12)
    s = estop(ideal, s, 6.0)
    assert (s.v, s.w) == (0.0, 0.0)


# ---------------------------------------------------------------- watchdog


def test_watchdog_stops_after_two_seconds_and_revives():
    s = start(AMIGO, v=0.3)
    s1 = advance(AMIGO, s, 1.999)
    assert not s1.stopped and s1.target_v == 0.3
    s2 = advance(AMIGO, s, 2.0)
    assert s2.stopped and s2.target_v == 0.0 and s2.watchdog_stops == 1 and report(s2)["stopped"]
    assert_allclose(s2.v, 0.3, rtol=0, atol=1e-12)  # decelerates from the deadline on
    s3 = advance(AMIGO, s, 2.4)
    assert s3.v == 0.0
    assert_allclose(s3.x, 0.15 + 0.3 + 0.06, rtol=0, atol=1e-12)
    assert advance(AMIGO, s, 10.0).x == s3.x and advance(AMIGO, s, 10.0).watchdog_stops == 1
    s4, outcome = receive_command(AMIGO, advance(AMIGO, s, 10.0), 10.0, 1, 0.3, 0.0)
    assert outcome == "executed" and not s4.stopped and s4.target_v == 0.3 and s4.last_cmd_t == 10.0
    assert advance(AMIGO, s4, 11.0).v == 0.3
    assert advance(AMIGO, s4, 12.0).stopped


def test_watchdog_before_any_command():
    s = initial_state((0.0, 0.0, 0.0), 5.0)
    assert not advance(AMIGO, s, 6.99).stopped
    s = advance(AMIGO, s, 7.0)
    assert s.stopped and (s.x, s.y, s.theta) == (0.0, 0.0, 0.0) and s.cmd_seq == -1
    assert report(s)["cmd_seq"] == -1


def test_regular_commands_keep_watchdog_quiet():
    s = start(AMIGO, v=0.2)
    for k in range(1, 60):
        s, outcome = receive_command(AMIGO, s, 0.1 * k, k, 0.2, 0.0)
        assert outcome == "executed"
    assert not s.stopped and s.watchdog_stops == 0


# ---------------------------------------------------------------- sequencing and e-stop


def test_stale_and_duplicate_are_counted_and_ignored():
    s = initial_state((0.0, 0.0, 0.0), 0.0)
    s, o = receive_command(NO_WD, s, 0.0, 5, 0.3, 0.0)
    assert o == "executed"
    s, o = receive_command(NO_WD, s, 0.1, 4, -0.3, 1.0)
    assert o == "stale"
    s, o = receive_command(NO_WD, s, 0.2, 5, -0.3, 1.0)
    assert o == "duplicate"
    s, o = receive_command(NO_WD, s, 0.3, 2, -0.3, 1.0)
    assert o == "stale"
    assert (s.executed, s.stale, s.duplicate) == (1, 2, 1)
    assert (s.target_v, s.target_w, s.cmd_seq, s.last_cmd_t) == (0.3, 0.0, 5, 0.0)
    s, o = receive_command(NO_WD, s, 0.4, 9, 0.1, 0.0)  # gaps are fine
    assert o == "executed" and s.cmd_seq == 9


def test_estop_latches_forever():
    s = advance(NO_WD, start(v=0.5, w=0.3), 3.0)
    assert s.v > 0
    s = estop(NO_WD, s, 3.0)
    assert s.estopped and (s.v, s.w, s.target_v, s.target_w) == (0.0, 0.0, 0.0, 0.0)
    assert report(s)["stopped"]
    pose = (s.x, s.y, s.theta)
    for k in range(10):
        s, o = receive_command(NO_WD, s, 3.0 + k, 100 + k, 0.5, 1.0)
        assert o == "estopped"
    s = advance(NO_WD, s, 100.0)
    assert (s.x, s.y, s.theta) == pose and s.ignored == 10 and s.estopped and s.cmd_seq == 0


def test_time_cannot_go_back():
    s = advance(AMIGO, start(AMIGO), 1.0)
    with pytest.raises(ValueError, match="cannot go back"):
        advance(AMIGO, s, 0.5)


# ---------------------------------------------------------------- integration accuracy


def test_exact_arc_agrees_with_quadrature():
    for th, v, w, dt in [(0.3, 0.5, 1.2, 0.7), (-2.0, -0.4, 5.0, 2.0), (1.0, 0.75, -0.01, 3.0)]:
        exact = fw._segment(th, v, 0.0, w, 0.0, dt)
        quad = fw._gl_segment(th, v, 0.0, w, 0.0, dt)
        assert_allclose(exact, quad, rtol=0, atol=1e-12)
    # w -> 0: the arc formula stays accurate (no cancellation) and tends to the straight line
    for w in (1e-2, 1e-4, 1.00001e-4, 1e-6, 1e-9, 1e-13):
        assert_allclose(fw._segment(0.7, 0.5, 0.0, w, 0.0, 2.0),
                        fw._gl_segment(0.7, 0.5, 0.0, w, 0.0, 2.0), rtol=0, atol=1e-14)
    assert_allclose(fw._segment(0.7, 0.5, 0.0, 1e-13, 0.0, 2.0), [math.cos(0.7), math.sin(0.7)],
                    rtol=0, atol=1e-12)


def test_quadrature_of_each_segment_ignores_the_others_panels():
    # one long turning ramp among short ones: every element's sum is the one it has alone, to
    # the bit (the kernel runs a panel only on the elements that have it), in any array shape
    rng = np.random.default_rng(3)
    n = 40
    th, v0, w0 = rng.uniform(-3, 3, n), rng.uniform(-0.7, 0.7, n), rng.uniform(-2.0, 2.0, n)
    av, aw = rng.choice([0.0, 0.3, -0.5], n), rng.choice([0.0, 1.0, -2.0], n)
    dt = rng.uniform(0.01, 0.3, n)
    dt[[5, 17]] = [25.0, 4.0]  # dozens of panels, and a handful
    gx, gy = fw._gl_segment(th, v0, av, w0, aw, dt)
    alone = np.array([fw._gl_segment(*(a[k] for a in (th, v0, av, w0, aw, dt))) for k in range(n)])
    assert np.array_equal(gx, alone[:, 0]) and np.array_equal(gy, alone[:, 1])
    bx, by = fw._gl_segment(th.reshape(4, 10), v0.reshape(4, 10), av.reshape(4, 10), w0.reshape(4, 10),
                            aw.reshape(4, 10), dt.reshape(4, 10))
    assert np.array_equal(bx.ravel(), gx) and np.array_equal(by.ravel(), gy)
    # and the long one is integrated, not cut at the others' panel count
    straight = fw._segment(th[5], v0[5], 0.0, w0[5], 0.0, dt[5])
    assert_allclose(fw._gl_segment(th[5], v0[5], 0.0, w0[5], 0.0, dt[5]), straight, rtol=0, atol=1e-9)


def _random_commands(seed, n=40):
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.05, 1.5, n))
    return [(float(t), k, float(rng.uniform(-1.0, 1.0)), float(rng.uniform(-6.0, 6.0)))
            for k, t in enumerate(times)]


def _drive(params, commands, step=None, t_end=None):
    s = initial_state((0.2, -0.1, 0.4), 0.0)
    for t, seq, v, w in commands:
        if step is not None:
            while s.t + step < t:
                s = advance(params, s, s.t + step)
        s, _ = receive_command(params, s, t, seq, v, w)
    t_end = commands[-1][0] + 3.0 if t_end is None else t_end
    if step is not None:
        while s.t + step < t_end:
            s = advance(params, s, s.t + step)
    return advance(params, s, t_end)


@pytest.mark.parametrize("params", [AMIGO, NO_WD, FirmwareParams.ideal()])
def test_one_call_equals_many_small_calls(params):
    cmds = _random_commands(3)
    one = _drive(params, cmds)
    many = _drive(params, cmds, step=0.0137)
    assert_allclose([many.x, many.y, many.theta, many.v, many.w],
                    [one.x, one.y, one.theta, one.v, one.w], rtol=0, atol=1e-9)


def _euler_reference(params, commands, t_end, dt):
    """Independent fine-step integration of the same firmware rules (explicit midpoint)."""
    x, y, th = 0.2, -0.1, 0.4
    v = w = 0.0
    tv = tw = 0.0
    last = 0.0
    i = 0
    n = int(round(t_end / dt))

    def step(cur, target, acc, dec, h):
        if cur == target:
            return cur
        if cur * target < 0 or abs(target) < abs(cur):
            a = dec
            goal = 0.0 if cur * target < 0 else target
        else:
            a, goal = acc, target
        nxt = cur + math.copysign(min(a * h, abs(goal - cur)), goal - cur)
        return nxt

    for k in range(n):
        t = k * dt
        while i < len(commands) and commands[i][0] <= t + 1e-12:
            _, _, cv, cw = commands[i]
            tv = max(-params.v_max, min(params.v_max, cv))
            tw = max(-params.w_max, min(params.w_max, cw))
            last = commands[i][0]
            i += 1
        if t >= last + params.watchdog_s:
            tv = tw = 0.0
        v1 = step(v, tv, params.accel_v, params.decel_v, dt)
        w1 = step(w, tw, params.accel_w, params.decel_w, dt)
        vm, wm = 0.5 * (v + v1), 0.5 * (w + w1)
        thm = th + 0.5 * wm * dt
        x += vm * math.cos(thm) * dt
        y += vm * math.sin(thm) * dt
        th += wm * dt
        v, w = v1, w1
    return x, y, th


def test_exact_integration_matches_fine_euler():
    # command times on the Euler grid so both see them at the same instant
    cmds = [(0.0, 0, 0.5, 1.0), (1.5, 1, 0.75, -3.0), (3.0, 2, -0.4, 2.0), (4.5, 3, 0.2, 0.0)]
    exact = _drive(AMIGO, cmds, t_end=8.0)
    got = np.array([exact.x, exact.y, exact.theta])
    coarse = np.abs(got - _euler_reference(AMIGO, cmds, 8.0, 1e-4)).max()
    fine = np.abs(got - _euler_reference(AMIGO, cmds, 8.0, 2e-5)).max()
    assert fine < 5e-5
    assert coarse / fine > 3.0  # the fine-step solution converges (first order) to ours


# ---------------------------------------------------------------- odometry noise


def test_odometry_noise_drifts_odometry_not_truth():
    noisy = replace(NO_WD, odom_noise_v=0.02, odom_noise_w=0.02)
    clean = _drive(NO_WD, _random_commands(5), step=0.1)

    def noisy_run(seed):
        rng = make_rng(seed, 1, ODOMETRY)
        s = initial_state((0.2, -0.1, 0.4), 0.0)
        for t, seq, v, w in _random_commands(5):
            while s.t + 0.1 < t:
                s = advance(noisy, s, s.t + 0.1, rng)
            s, _ = receive_command(noisy, s, t, seq, v, w, rng)
        while s.t + 0.1 < clean.t:
            s = advance(noisy, s, s.t + 0.1, rng)
        return advance(noisy, s, clean.t, rng)

    a, b, c = noisy_run(1), noisy_run(1), noisy_run(2)
    assert_allclose([a.x, a.y, a.theta], [clean.x, clean.y, clean.theta], rtol=0, atol=1e-12)
    drift = math.hypot(a.ox - a.x, a.oy - a.y)
    assert drift > 1e-3 and abs(a.otheta - a.theta) > 1e-4
    assert (a.ox, a.oy, a.otheta) == (b.ox, b.oy, b.otheta)  # same seed, same drift
    assert (a.ox, a.oy) != (c.ox, c.oy)
    assert report(a)["x"] == a.ox and truth(a)["x"] == a.x
    assert (clean.ox, clean.oy, clean.otheta) == (clean.x, clean.y, clean.theta)


def test_noise_needs_rng():
    noisy = replace(NO_WD, odom_noise_v=0.02)
    with pytest.raises(ValueError, match="rng"):
        advance(noisy, start(noisy, v=0.3), 1.0)


# ---------------------------------------------------------------- reports


def test_report_and_truth_wrap_theta():
    s = advance(NO_WD, start(w=5.0), 10.0)
    assert s.theta > math.pi
    r, tr = report(s), truth(s)
    assert -math.pi < r["theta"] <= math.pi
    assert_allclose(math.cos(r["theta"]), math.cos(s.otheta), rtol=0, atol=1e-12)
    assert set(r) == {"x", "y", "theta", "v", "w", "cmd_seq", "stopped"}
    assert set(tr) == {"x", "y", "theta"}
    assert wrap_angle(math.pi) == math.pi and wrap_angle(-math.pi) == math.pi
    assert_allclose(wrap_angle(3 * math.pi / 2), -math.pi / 2, rtol=0, atol=1e-15)


def test_the_steps_of_a_row_are_summed_in_time_order():
    # the displacement of every step is computed at once, then added step after step: the sum
    # must be the loop's x = x + dx, not a pairwise sum (which rounds differently)
    rng = np.random.default_rng(3)
    start = rng.uniform(-1, 1, 5)
    steps = rng.uniform(-1, 1, (40, 5)) * 10.0 ** rng.integers(-12, 3, (40, 5))
    looped = start.copy()
    for d in steps:
        looped = looped + d
    summed = fw._running_sum(start, steps)
    assert summed.tobytes() == looped.tobytes()
    assert (start + steps.sum(axis=0)).tobytes() != looped.tobytes()  # the data tell the two apart


def test_the_verdict_rule_over_arrays_is_the_one_command_rule():
    """command_outcomes (an agent's batch of copies) names what command_outcome (a copy alone)
    names, for every e-stop state and every order of the seqs."""
    from emulator.firmware import OUTCOMES, command_outcome, command_outcomes

    cases = [(e, c, s) for e in (False, True) for c in (-1, 0, 3) for s in (0, 2, 3, 4)]
    estopped, current, seq = (np.array(column) for column in zip(*cases))
    got = [OUTCOMES[code] for code in command_outcomes(estopped, current, seq).tolist()]
    assert got == [command_outcome(e, c, s) for e, c, s in cases]
    assert set(got) == set(OUTCOMES)
