"""Wi-Fi link model: statistics against theory (3 sigma, fixed seeds), determinism, config."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from numpy.testing import assert_allclose
from scipy import stats

from emulator.link import PROFILES, LinkModel, LinkParams, NetworkParams
from emulator.seeding import DOWNLINK, UPLINK, make_rng
from fleet.errors import ConfigError

N = 10_000
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def model(seed=7, **kw) -> LinkModel:
    return LinkModel(LinkParams(**kw), make_rng(seed, 1, DOWNLINK))


def send(link: LinkModel, n=N, spacing=0.001):
    return [link.transmit(k * spacing) for k in range(n)]


def delays(link: LinkModel, n=N):
    return np.array([link.delay() for _ in range(n)]) * 1e3  # ms


def within_3_sigma(observed, expected, sigma):
    assert abs(observed - expected) <= 3.0 * sigma, (observed, expected, sigma)


def check_moments(sample, dist):
    """Sample mean and std against a scipy distribution, 3 sigma each."""
    n = len(sample)
    mean, var, kurt = (float(v) for v in dist.stats(moments="mvk"))
    mu4 = (kurt + 3.0) * var * var
    within_3_sigma(sample.mean(), mean, math.sqrt(var / n))
    # delta method: Var(s^2) ~ (mu4 - var^2) / n, s = sqrt(s^2)
    within_3_sigma(sample.std(ddof=1), math.sqrt(var), math.sqrt((mu4 - var * var) / n) / (2 * math.sqrt(var)))


# ---------------------------------------------------------------- loss


def test_random_loss_rate():
    out = send(model(loss=0.1))
    lost = sum(1 for a in out if not a) / N
    within_3_sigma(lost, 0.1, math.sqrt(0.1 * 0.9 / N))


def _loss_runs(out):
    lost = np.array([not a for a in out], dtype=int)
    edges = np.diff(np.concatenate([[0], lost, [0]]))
    return lost, np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def test_gilbert_elliott_loss_rate_and_burst_length():
    p, r = 0.02, 0.25
    link = model(loss_model="gilbert_elliott", p=p, r=r)
    lost, runs = _loss_runs(send(link))
    pi_bad = p / (p + r)
    assert_allclose(link.params.mean_loss, pi_bad, rtol=1e-12, atol=0)
    lam = 1.0 - p - r  # second eigenvalue of the chain: lag-k autocorrelation lam**k
    within_3_sigma(lost.mean(), pi_bad, math.sqrt(pi_bad * (1 - pi_bad) / N * (1 + lam) / (1 - lam)))
    # bad spells (= loss bursts, as loss_bad = 1, loss_good = 0) are geometric with mean 1/r
    within_3_sigma(runs.mean(), 1.0 / r, math.sqrt((1 - r) / r**2 / len(runs)))
    assert len(runs) > 120  # about N pi_bad r = 185 bursts


def test_gilbert_elliott_p_derived_from_loss():
    params = LinkParams(loss_model="gilbert_elliott", loss=0.05, r=0.25)
    assert_allclose(params.ge_p, 0.25 * 0.05 / 0.95, rtol=1e-12, atol=0)
    assert_allclose(params.mean_loss, 0.05, rtol=1e-12, atol=0)
    lost, runs = _loss_runs(send(LinkModel(params, make_rng(3, 1, UPLINK))))
    p, r = params.ge_p, 0.25
    lam = 1.0 - p - r
    within_3_sigma(lost.mean(), 0.05, math.sqrt(0.05 * 0.95 / N * (1 + lam) / (1 - lam)))
    within_3_sigma(runs.mean(), 4.0, math.sqrt(0.75 / 0.25**2 / len(runs)))


def test_gilbert_elliott_with_netem_h_k():
    params = LinkParams.from_mapping(
        {"loss_model": "gilbert_elliott", "p": 0.05, "r": 0.2, "h": 0.3, "k": 0.98}, "network.uplink")
    assert_allclose([params.loss_bad, params.loss_good], [0.7, 0.02], rtol=0, atol=1e-15)
    expected = 0.02 + (0.7 - 0.02) * 0.05 / 0.25
    assert_allclose(params.mean_loss, expected, rtol=1e-12, atol=0)
    lost = np.array([not a for a in send(LinkModel(params, make_rng(11, 2, UPLINK)))], dtype=float)
    batches = lost.reshape(100, -1).mean(axis=1)  # batch means: batches far longer than a burst
    within_3_sigma(lost.mean(), expected, batches.std(ddof=1) / math.sqrt(len(batches)))


# ---------------------------------------------------------------- delay


@pytest.mark.parametrize("delay, jitter", [(10.0, 5.0), (5.0, 5.0), (0.0, 3.0)])
def test_normal_delay_is_truncated_normal(delay, jitter):
    sample = delays(model(delay_ms=delay, jitter_ms=jitter))
    assert sample.min() >= 0.0
    dist = stats.truncnorm((0.0 - delay) / jitter, np.inf, loc=delay, scale=jitter)
    assert_allclose(LinkParams(delay_ms=delay, jitter_ms=jitter).delay_moments(),
                    [dist.mean(), dist.std()], rtol=1e-9, atol=0)
    check_moments(sample, dist)


@pytest.mark.parametrize("delay, jitter", [(10.0, 2.0), (2.0, 2.0)])
def test_uniform_delay(delay, jitter):
    sample = delays(model(delay_ms=delay, jitter_ms=jitter, distribution="uniform"))
    lo, hi = max(0.0, delay - math.sqrt(3) * jitter), delay + math.sqrt(3) * jitter
    assert lo <= sample.min() and sample.max() <= hi
    dist = stats.uniform(loc=lo, scale=hi - lo)
    assert_allclose(LinkParams(delay_ms=delay, jitter_ms=jitter, distribution="uniform").delay_moments(),
                    [dist.mean(), dist.std()], rtol=1e-12, atol=0)
    check_moments(sample, dist)


def test_pareto_delay_mean_and_std():
    # alpha ~ 11: the 4th moment exists, so the 3-sigma bound on the sample std is meaningful
    params = LinkParams(delay_ms=20.0, jitter_ms=2.0, distribution="pareto")
    alpha, xm = params.pareto_shape
    assert alpha > 8
    dist = stats.pareto(alpha, scale=xm)
    assert_allclose([dist.mean(), dist.std()], [20.0, 2.0], rtol=1e-12, atol=0)
    sample = delays(LinkModel(params, make_rng(5, 1, DOWNLINK)))
    assert sample.min() >= xm
    check_moments(sample, dist)


def test_pareto_heavy_tail_matches_its_cdf():
    params = LinkParams(delay_ms=40.0, jitter_ms=25.0, distribution="pareto")
    alpha, xm = params.pareto_shape
    sample = delays(LinkModel(params, make_rng(6, 1, DOWNLINK)), n=10_000)
    assert stats.kstest(sample, stats.pareto(alpha, scale=xm).cdf).pvalue > 1e-3
    within_3_sigma(sample.mean(), 40.0, 25.0 / math.sqrt(len(sample)))


def test_arrivals_never_before_send_and_reorder_with_jitter():
    for dist in ("normal", "uniform"):
        out = send(model(delay_ms=0.0, jitter_ms=5.0, distribution=dist), n=10_000)
        assert all(a >= k * 0.001 for k, arr in enumerate(out) for a in arr)
    arrivals = [a[0] for a in send(model(delay_ms=10.0, jitter_ms=5.0), n=10_000)]
    inversions = sum(1 for a, b in zip(arrivals, arrivals[1:]) if b < a)
    assert inversions > 1000  # 1 ms spacing, 5 ms jitter: reordering is common
    steady = [a[0] for a in send(model(delay_ms=10.0), n=1000)]
    assert steady == sorted(steady)
    assert_allclose(np.array(steady) - 0.001 * np.arange(1000), 0.010, rtol=0, atol=1e-12)


# ---------------------------------------------------------------- duplication, determinism


def test_duplication_rate():
    out = send(model(duplicate=0.05, loss=0.1, delay_ms=5, jitter_ms=2))
    delivered = [a for a in out if a]
    dup = sum(1 for a in delivered if len(a) == 2) / len(delivered)
    within_3_sigma(dup, 0.05, math.sqrt(0.05 * 0.95 / len(delivered)))
    assert all(a[0] <= a[1] for a in delivered if len(a) == 2)
    assert any(a[0] != a[1] for a in delivered if len(a) == 2)  # each copy has its own delay


def test_same_seed_same_sequence_different_seed_different():
    kw = dict(delay_ms=10.0, jitter_ms=5.0, loss=0.2, duplicate=0.05)
    assert send(model(1, **kw), n=2000) == send(model(1, **kw), n=2000)
    assert send(model(1, **kw), n=2000) != send(model(2, **kw), n=2000)
    net = NetworkParams.from_config({"profile": "wifi-congested", "seed": 4})
    d1, u1 = net.link_models(1)
    d1b, _ = net.link_models(1)
    d2, _ = net.link_models(2)
    a, b, c, u = (send(m, n=1000) for m in (d1, d1b, d2, u1))
    assert a == b and a != c and a != u


def test_perfect_link():
    link = LinkModel(LinkParams(), make_rng(1, 1, DOWNLINK))
    assert link.params.is_perfect
    assert [link.transmit(t) for t in (0.1, 0.2, 0.2)] == [[0.1], [0.2], [0.2]]
    assert NetworkParams.from_config(None).is_perfect
    assert not LinkParams(loss=0.01).is_perfect and not LinkParams(jitter_ms=1).is_perfect


# ---------------------------------------------------------------- configuration


@pytest.mark.parametrize(
    "block, match",
    [
        ({"loss": 1.5}, r"^network\.downlink\.loss: must be in \[0, 1\]"),
        ({"loss": -0.1}, r"^network\.downlink\.loss"),
        ({"delay_ms": -1}, r"^network\.downlink\.delay_ms: must be >= 0"),
        ({"jitter_ms": float("nan")}, r"^network\.downlink\.jitter_ms: must be finite"),
        ({"delay_ms": float("inf")}, r"^network\.downlink\.delay_ms: must be finite"),
        ({"duplicate": 2}, r"^network\.downlink\.duplicate"),
        ({"delay_ms": "20"}, r"^network\.downlink\.delay_ms: must be a number"),
        ({"loss": True}, r"must be a number"),
        ({"delay": 20}, r"^network\.downlink\.delay: unknown key; did you mean 'delay_ms'"),
        ({"distribution": "gauss"},
         r"distribution: unknown distribution \(valid: normal, uniform, pareto\) \(got 'gauss'\)"),
        ({"distribution": "paretto"}, r"did you mean 'pareto'"),
        ({"loss_model": "gilbert"},
         r"loss_model: unknown loss model; did you mean 'gilbert_elliott'\? \(valid: random, gilbert_elliott\)"),
        ({"loss_model": "gilbert_elliott", "p": 0.1}, r"^network\.downlink\.r: gilbert_elliott needs r"),
        ({"loss_model": "gilbert_elliott", "p": 0.1, "r": 0.5, "loss": 0.1}, r"either loss or p"),
        ({"loss_model": "gilbert_elliott", "r": 0.5, "loss": 0.9}, r"too high for r"),
        ({"distribution": "pareto", "jitter_ms": 5}, r"delay_ms: must be > 0 for a pareto"),
        ({"h": 1.5}, r"^network\.downlink\.h: must be a number in \[0, 1\]"),
        ({"h": 0.5, "loss_bad": 0.5}, r"give h or loss_bad"),
        ([1, 2], r"^network\.downlink: must be a mapping"),
    ],
)
def test_link_validation(block, match):
    with pytest.raises(ConfigError, match=match):
        NetworkParams.from_config({"downlink": block})


@pytest.mark.parametrize(
    "value, match",
    [
        ({"seed": -1}, r"^network\.seed: must be a non-negative integer"),
        ({"seed": 1.5}, r"^network\.seed"),
        ({"sed": 1}, r"^network\.sed: unknown key; did you mean 'seed'"),
        ({"profile": "wifi-congestd"}, r"^network\.profile: unknown profile; did you mean 'wifi-congested'"),
        ({"robots": {0: {}}}, r"^network\.robots\.0: robot id must be a positive integer"),
        ({"robots": {2: {"downlnk": {}}}}, r"^network\.robots\.2\.downlnk: unknown key; did you mean 'downlink'"),
        ({"robots": {2: {"uplink": {"loss": 3}}}}, r"^network\.robots\.2\.uplink\.loss"),
        ({"robots": [1]}, r"^network\.robots: must be a mapping"),
        ("wifi-good", r"^network: must be a mapping"),
    ],
)
def test_network_validation(value, match):
    with pytest.raises(ConfigError, match=match):
        NetworkParams.from_config(value)


def test_contract_example_block():
    net = NetworkParams.from_config({
        "downlink": {"delay_ms": 20, "jitter_ms": 5, "loss": 0.01},
        "uplink": {"delay_ms": 20, "jitter_ms": 5, "loss": 0.01},
        "seed": 1,
    })
    assert net.downlink == LinkParams(delay_ms=20.0, jitter_ms=5.0, loss=0.01) == net.uplink
    assert net.for_robot(3) == (net.downlink, net.uplink) and net.seed == 1


def test_per_robot_overrides_merge_over_fleet_block():
    net = NetworkParams.from_config({
        "profile": "wifi-typical",
        "downlink": {"delay_ms": 30},
        "robots": {2: {"downlink": {"loss": 0.5}}, 3: {"uplink": {"distribution": "uniform"}}},
    })
    assert net.downlink == LinkParams(delay_ms=30.0, jitter_ms=5.0, loss=0.01)
    d2, u2 = net.for_robot(2)
    assert d2 == LinkParams(delay_ms=30.0, jitter_ms=5.0, loss=0.5) and u2 == net.uplink
    d3, u3 = net.for_robot(3)
    assert d3 == net.downlink and u3.distribution == "uniform" and u3.delay_ms == 10.0
    assert net.for_robot(1) == (net.downlink, net.uplink)
    # a Gilbert-Elliott p in an override replaces the profile's target loss, and vice versa
    ge = NetworkParams.from_config({"profile": "congested", "robots": {1: {"downlink": {"p": 0.02}}}})
    assert ge.for_robot(1)[0].ge_p == 0.02 and ge.for_robot(1)[0].loss == 0.0
    assert_allclose(ge.downlink.mean_loss, 0.05, rtol=1e-12, atol=0)


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_yaml_profiles_match_builtin(name):
    block = yaml.safe_load((CONFIGS / f"{name}.yaml").read_text())["network"]
    from_yaml = NetworkParams.from_config(block)
    builtin = NetworkParams.from_config({"profile": name})
    assert (from_yaml.downlink, from_yaml.uplink) == (builtin.downlink, builtin.uplink)
    assert builtin.profile == name
    short = name.removeprefix("wifi-")
    assert NetworkParams.from_config({"profile": short}).downlink == builtin.downlink


def test_profile_numbers_are_plausible():
    good, typical, congested = (NetworkParams.from_config({"profile": p}).downlink
                                for p in ("good", "typical", "congested"))
    assert (good.delay_ms, good.jitter_ms, good.mean_loss) == (2.0, 1.0, 0.0)
    assert (typical.delay_ms, typical.jitter_ms, typical.mean_loss) == (10.0, 5.0, 0.01)
    assert (congested.delay_ms, congested.jitter_ms) == (40.0, 25.0)
    assert_allclose(congested.mean_loss, 0.05, rtol=1e-12, atol=0)
    assert congested.loss_model == "gilbert_elliott" and 1.0 / congested.r == 4.0
