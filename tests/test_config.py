"""Configuration loading: the paper's configs, rigidity rejections, Assumption 1, field-path errors."""

import copy
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from numpy.testing import assert_allclose

from fleet.config import load_config, parse_config
from fleet.control.rigidity import laman_redundant_edge, rigidity_matrix
from fleet.errors import ConfigError
from fleet.run.claim import CLAIM_WINDOW_S

LAB = yaml.safe_load(open("configs/lab.yaml"))


def lab(**changes):
    raw = copy.deepcopy(LAB)
    raw.update(changes)
    return raw


def initial_angle_errors(config):
    law = config.control.law()
    return law(0.0, config.initial_poses(), config.v0(0.0), config.v0_dot(0.0)).theta_error


def test_paper_initial_angle_errors_section_v():
    config = load_config("configs/pentagon.yaml")
    assert_allclose(initial_angle_errors(config), [0.4234, -0.4539, 0.5591, -0.1146, -0.2002], atol=1e-4)


def test_paper_initial_angle_errors_section_vi():
    config = load_config("configs/lab.yaml")
    assert_allclose(initial_angle_errors(config), [-0.3991, -0.8971, -0.7498], atol=1e-4)


def test_desired_shape_is_realised():
    config = load_config("configs/pentagon.yaml")
    p = config.formation.desired_positions
    e = config.formation.edges
    assert_allclose(np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1), config.formation.distances, atol=1e-8)
    assert np.linalg.matrix_rank(rigidity_matrix(p, e)) == 2 * 5 - 3


def test_shapes_are_realised_from_a_poor_guess_and_without_scipy():
    """The Levenberg-Marquardt search finds the pentagon's shape from collinear start poses (the
    guess is rank-deficient there), and reading a configuration does not import scipy (0.6 s of
    every process's start-up)."""
    from fleet.control.rigidity import realise_distances

    config = load_config("configs/pentagon.yaml")
    e, d = config.formation.edges, config.formation.distances
    guess = np.column_stack((np.arange(5.0), np.zeros(5)))
    p = realise_distances(5, e, d, guess, np.random.default_rng(0))
    assert p is not None
    assert_allclose(np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1), d, rtol=0, atol=1e-8)
    code = ("import sys; from fleet.config import load_config; c = load_config('configs/lab.yaml'); "
            "print(c.runtime.claim_window_s, sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1]).stdout.split(maxsplit=1)
    assert float(out[0]) == CLAIM_WINDOW_S and out[1].strip() == "[]"


def test_rigidity_matrix_is_half_the_jacobian_of_the_edge_function():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(4, 2))
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [0, 2]])
    r = rigidity_matrix(p, edges)
    h = 1e-6
    for c in range(8):
        dp = np.zeros(8)
        dp[c] = h
        plus = np.linalg.norm((p + dp.reshape(4, 2))[edges[:, 0]] - (p + dp.reshape(4, 2))[edges[:, 1]], axis=1) ** 2
        minus = np.linalg.norm((p - dp.reshape(4, 2))[edges[:, 0]] - (p - dp.reshape(4, 2))[edges[:, 1]], axis=1) ** 2
        assert_allclose(0.5 * (plus - minus) / (2 * h), r[:, c], atol=1e-8)
    # Lemma 1: a common translation is in the kernel
    assert_allclose(r @ np.tile([0.3, -0.7], 4), 0.0, atol=1e-12)


def test_pebble_game_finds_the_over_braced_subgraph():
    # K4 has 6 edges on 4 vertices (2k-3 = 5): the last edge over-braces all four
    k4 = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    edge, vertices = laman_redundant_edge(4, k4)
    assert edge == 5 and vertices == (0, 1, 2, 3)
    # a triangle plus a dangling vertex braced twice to it is Laman
    assert laman_redundant_edge(4, np.array([[0, 1], [1, 2], [0, 2], [2, 3], [1, 3]])) is None


@pytest.mark.parametrize(
    "formation, match",
    [
        ({"edges": [[1, 2], [1, 3]], "distances": [1.0, 1.0]}, r"2 edges for 3 robots"),
        (
            {"edges": [[1, 2], [1, 3], [2, 3], [2, 4], [3, 4], [1, 4]], "distances": [1] * 6},
            r"formation.edges\[5\].*over-braces",
        ),
        ({"edges": [[1, 2], [1, 3], [2, 3]], "distances": [1.0, 1.0, 3.0]}, r"triangle inequality"),
        # collinear desired shape (d23 = d12 + d13): flexes to first order
        ({"edges": [[1, 2], [1, 3], [2, 3]], "distances": [1.0, 1.0, 2.0]}, r"not infinitesimally rigid"),
        ({"edges": [[1, 2], [1, 9], [2, 3]], "distances": [1.0, 1.0, 1.0]}, r"edges\[1\].*unknown robot 9"),
        ({"edges": [[1, 2], [1, 3], [2, 3]], "distances": [1.0, 1.0]}, r"formation.distances.*3 distances"),
        ({"edges": [[1, 2], [2, 1], [2, 3]], "distances": [1.0, 1.0, 1.0]}, r"duplicate edge"),
    ],
)
def test_non_rigid_or_unrealisable_formations_are_rejected(formation, match):
    raw = lab(formation=formation)
    if len(formation["edges"]) == 6:
        raw["robots"] = raw["robots"] + [{"id": 4, "pose": [0.2, 0.9, 0.0]}]
    with pytest.raises(ConfigError, match=match):
        parse_config(raw)


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"duration_s": 0}, r"^duration_s: expected a positive number"),
        ({"rate_hz": -1}, r"^rate_hz: expected a positive number"),
        ({"rate_hz": float("nan")}, r"^rate_hz: expected a finite number"),
        ({"robots": [{"id": 1, "pose": [0, 0, 0]}, {"id": 1, "pose": [1, 0, 0]}]}, r"robots\[1\].id: duplicate"),
        ({"robots": [{"id": 0, "pose": [0, 0, 0]}]}, r"robots\[0\].id: expected a positive integer"),
        ({"reference_velocity": ["0.1", "__import__('os').system('true')"]}, r"reference_velocity\[1\].*not allowed"),
        ({"reference_velocity": ["0.1", "0.1*cos(x)"]}, r"reference_velocity\[1\]: unknown name 'x'"),
        ({"duraton_s": 5}, r"duraton_s: unknown key; did you mean 'duration_s'"),
        ({"controller": {"law": "pid"}}, r"controller.law: expected one of"),
        (
            {"controller": {"fixed_time_ppc": {"beta": {"initial": 1.0, "final": 2.0, "rate": 0.1}}}},
            r"controller.fixed_time_ppc.beta.final: must be below initial",
        ),
        (
            {"controller": {"fixed_time_ppc": {"beta": {"initial": 1.0, "final": 0.1, "rate": 0}}}},
            r"beta.rate: expected a positive number",
        ),
        ({"controller": {"fixed_time_ppc": {"safe_distance": 1.0}}}, r"safe_distance: must be below the desired"),
        ({"controller": {"fixed_time_ppc": {"sensing_range": 1.0}}}, r"formation.distances\[0\].*sensing range"),
        ({"controller": {"fixed_time_ppc": {"k": [1, 2]}}}, r"fixed_time_ppc.k: expected one number or 3"),
        ({"controller": {"fixed_time_ppc": {"theta_max": 2.0}}}, r"theta_max: must be at most pi/2"),
        ({"network": {"downlink": {"loss": 1.5}}}, r"network.downlink.loss"),
        ({"network": {"uplink": {"delay_ms": -3}}}, r"network.uplink.delay_ms"),
    ],
)
def test_bad_fields_name_their_path(changes, match):
    raw = lab(**changes)
    if "controller" in changes:
        merged = copy.deepcopy(LAB["controller"])
        for key, value in changes["controller"].items():
            merged[key] = {**merged.get(key, {}), **value} if isinstance(value, dict) else value
        raw["controller"] = merged
    with pytest.raises(ConfigError, match=match):
        parse_config(raw)


def test_assumption_1_distance():
    raw = lab(robots=[{"id": 1, "pose": [0.3, 0.2, 0]}, {"id": 2, "pose": [0, 0, 0]}, {"id": 3, "pose": [0.75, -0.5, 0]}])
    with pytest.raises(ConfigError, match=r"Assumption 1: initial distance of robots 1 and 2"):
        parse_config(raw)


def test_assumption_1_angle():
    # robot 2 facing away from its desired heading (about pi from it)
    raw = lab(robots=[{"id": 1, "pose": [0.95, 0.6, 0]}, {"id": 2, "pose": [0, 0, math.pi]},
                      {"id": 3, "pose": [0.75, -0.5, 0]}])
    with pytest.raises(ConfigError, match=r"robots\[1\].pose: Assumption 1: initial angle error"):
        parse_config(raw)


def test_yaml_errors_report_the_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nrobots: [\n  {id: 1\n")
    with pytest.raises(ConfigError, match=r"YAML syntax error at line \d+"):
        load_config(bad)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(ConfigError, match="empty"):
        load_config(empty)
    listing = tmp_path / "list.yaml"
    listing.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_config(listing)


def test_expression_derivative_is_used_for_v0_dot():
    config = load_config("configs/lab.yaml")
    h = 1e-6
    for t in (0.0, 3.0, 40.0):
        assert_allclose(config.v0_dot(t), (config.v0(t + h) - config.v0(t - h)) / (2 * h), atol=1e-8)


def test_arcos_links_and_parameters_are_configuration():
    """Per robot ``arcos:`` (tcp or serial) and ``emulate_network``; ``robot_model.arcos``
    through ArcosParams.from_config beside the firmware limits; absent means emulated robots
    and the AmigoBot's amigo.p factors."""
    raw = lab(robots=[{"id": 1, "pose": [0.95, 0.6, 0.0], "arcos": "serial:/dev/ttyUSB0@38400"},
                      {"id": 2, "pose": [0.0, 0.0, 0.0], "arcos": "tcp:10.0.0.12:8101", "emulate_network": True},
                      {"id": 3, "pose": [0.75, -0.5, 0.0]}],
              robot_model={"v_max": 0.7, "arcos": {"dist_conv_factor": 1.0, "vel_conv_factor": 1.0,
                                                   "robot_subclass": "amigo-sh"}})
    config = parse_config(raw)
    assert [(r.arcos, r.emulate_network) for r in config.robots] == [
        ("serial:/dev/ttyUSB0@38400", False), ("tcp:10.0.0.12:8101", True), (None, False)]
    assert config.robot_model.v_max == 0.7
    a = config.arcos
    assert (a.dist_conv_factor, a.vel_conv_factor, a.robot_subclass) == (1.0, 1.0, "amigo-sh")
    assert (a.angle_conv_factor, a.diff_conv_factor, a.watchdog_s) == (0.00153, 0.011, 2.0)  # amigo.p / AmigoSH
    plain = load_config("configs/lab.yaml")
    assert all(r.arcos is None for r in plain.robots)
    assert plain.arcos.dist_conv_factor == 0.5083 and plain.arcos.vel_conv_factor == 0.6154
    # two TCP ports of one host are two robot links (one device at two baud rates is one: test_config_errors)
    raw["robots"][2]["arcos"] = "tcp:10.0.0.12:8102"
    assert parse_config(raw).robot(3).arcos == "tcp:10.0.0.12:8102"
