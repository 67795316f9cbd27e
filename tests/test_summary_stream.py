"""The streaming summary: blocks, grid and counts do not depend on how the run is cut up.

SummaryReducer and TruthAligner replace an in-memory history; these tests show that feeding
them in pieces of any size gives exactly what the whole run gives at once, that the grid merge
only acts where report times crowd, and that the digest's memory does not grow with the run.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.config import load_config, load_config_text
from fleet.log.digest import RunDigest
from fleet.log.layout import parse_robot_topic
from fleet.log.summary import SummaryReducer, TruthAligner, summarize, truth_trajectory
from fleet.net import wire
from fleet.net.samples import Received, expand_rows, received_many_of
from fleet.run.virtual import run_virtual
from robot_agent.core import build_core

CONFIGS = "configs"


@pytest.fixture(scope="module")
def lab():
    return load_config(f"{CONFIGS}/lab.yaml")


@pytest.fixture(scope="module")
def lab_run(lab):
    return run_virtual(lab, duration_s=20.0)


def _pieces(rng, n, max_piece):
    cuts = np.cumsum(rng.integers(1, max_piece + 1, size=n))
    return np.concatenate([[0], cuts[cuts < n], [n]])


def test_summary_reduced_in_random_blocks_equals_the_whole(lab, lab_run):
    traj = lab_run.trajectory
    whole = summarize(lab.control, lab.name, lab.controller.law, "sampled", traj, 1.0)
    rng = np.random.default_rng(3)
    for max_piece in (1, 7, 50):
        reducer = SummaryReducer(lab.control, lab.controller.law)
        edges = _pieces(rng, traj.t.size, max_piece)
        for a, b in zip(edges[:-1], edges[1:]):
            reducer.add(traj.t[a:b], traj.poses[a:b])
        assert reducer.result(lab.name, "sampled", 1.0) == whole, max_piece


def test_a_large_fleet_reduces_more_often_to_the_same_summary(lab, monkeypatch):
    """The digest reduces a fleet's ground truth every REDUCE_EVERY_TICKS ticks, more often as
    the fleet grows (about REDUCE_ROWS reports a reduction: a real-time tick is not held up by a
    second of a large fleet's truth at once); the summary is the same at any cadence."""
    from fleet.log import digest

    assert [digest.reduce_every(n) for n in (1, 3, 100, 101, 250, 999, 1000, 5000)] == [10, 10, 10, 9, 4, 1, 1, 1]
    reduce = digest.RunDigest._reduce
    reductions = []
    monkeypatch.setattr(digest.RunDigest, "_reduce", lambda self, final=False: (reductions.append(final),
                                                                               reduce(self, final))[1])
    summaries, counts = [], []
    for rows in (digest.REDUCE_ROWS, 3, 9):  # at 3 robots: every 10 ticks, then every tick, every 3
        monkeypatch.setattr(digest, "REDUCE_ROWS", rows)
        reductions.clear()
        summary = run_virtual(lab, duration_s=6.0, keep_trajectory=False).summary()
        for key in ("compute_s", "control_compute_s", "cpu_s", "over_budget"):
            summary.pop(key, None)
        summaries.append(summary)
        counts.append(reductions.count(False))
    assert counts == [6, 60, 20]  # 60 ticks
    assert summaries[1] == summaries[0] and summaries[2] == summaries[0]


def test_settling_time_across_a_block_boundary(lab, lab_run):
    """The last sample outside the tolerance ends a block: the settling time is the next block's first."""
    traj = lab_run.trajectory
    whole = summarize(lab.control, lab.name, lab.controller.law, "sampled", traj, 1.0)
    settle = whole["settling_time_s"]
    assert settle is not None and 1.0 < settle < 19.0
    k = int(np.flatnonzero(traj.t == settle)[0])  # the first sample inside for good
    reducer = SummaryReducer(lab.control, lab.controller.law)
    reducer.add(traj.t[:k], traj.poses[:k])
    reducer.add(traj.t[k:], traj.poses[k:])
    assert reducer.result(lab.name, "sampled", 1.0)["settling_time_s"] == settle
    # a run that ends outside the tolerance has no settling time
    short = SummaryReducer(lab.control, lab.controller.law)
    short.add(traj.t[:k], traj.poses[:k])
    assert short.result(lab.name, "sampled", 1.0)["settling_time_s"] is None


def _reports(rng, robots, t_end, period=0.1, phases=None):
    """Each robot reports on its own phase; headings wind past +-pi so unwrapping matters."""
    out = {}
    for k, rid in enumerate(robots):
        t = np.arange(rng.uniform(0, period) if phases is None else phases[k], t_end, period)
        theta = np.angle(np.exp(1j * (3.0 * t + k)))
        out[rid] = [(float(s), float(np.cos(s) + k), float(np.sin(s)), float(th)) for s, th in zip(t, theta)]
    return out


def test_aligner_fed_in_pieces_equals_the_whole_run():
    rng = np.random.default_rng(0)
    robots = (1, 2, 3, 4)
    samples = _reports(rng, robots, 12.0)
    t0, t_end = 1.05, 11.5
    whole = truth_trajectory(robots, samples, t0, t_end)
    aligner = TruthAligner(robots)
    merged = sorted((row[0], rid, row) for rid, rows in samples.items() for row in rows)
    aligner.start(t0)
    blocks = []
    for i, (_, rid, row) in enumerate(merged):
        aligner.add(rid, *row)
        if i % 5 == 0:
            blocks.extend(aligner.ready(until=min(row[0] - 0.3, t_end)))  # the digest: the last tick
    aligner.end(t_end)
    blocks.extend(aligner.finish())
    t = np.concatenate([b[0] for b in blocks])
    poses = np.concatenate([b[1] for b in blocks])
    assert len(blocks) > 10
    np.testing.assert_array_equal(t, whole.t)
    np.testing.assert_array_equal(poses, whole.poses)
    assert t[0] == 0.0 and math.isclose(t[-1], t_end - t0)
    # the heading is interpolated unwrapped: between two reports on either side of +-pi the
    # interpolated heading stays near pi, never swings through 0
    assert np.all(np.abs(np.diff(np.unwrap(poses[:, 0, 2]))) < 0.5)


def test_aligned_poses_are_each_robots_own_interpolation():
    # the reference, robot by robot: numpy's interp of its unwrapped reports at the grid times
    # (held at the ends), to the bit; robots report on their own phases, two robots share a
    # stamp and one reports the same instant twice
    rng = np.random.default_rng(4)
    robots = (3, 7, 8, 11, 20)
    samples = _reports(rng, robots, 6.0)
    samples[8] = [(s, x + 1.0, y, th) for s, x, y, th in samples[7]]  # robot 7's stamps
    twice = samples[11][20]
    samples[11].insert(21, (twice[0], twice[1] + 0.5, twice[2], twice[3]))
    t0, t_end = 0.23, 5.95
    traj = truth_trajectory(robots, samples, t0, t_end)
    for k, rid in enumerate(robots):
        a = np.array(samples[rid])
        theta = np.unwrap(a[:, 3])
        for c, values in enumerate((a[:, 1], a[:, 2], theta)):
            ref = np.interp(traj.t + t0, a[:, 0], values)
            if c == 2:
                ref = np.angle(np.exp(1j * ref))
                assert np.allclose(traj.poses[:, k, c], ref, rtol=0, atol=1e-12)
            else:
                assert np.array_equal(traj.poses[:, k, c], ref)


def test_grid_times_merge_only_where_they_crowd():
    rng = np.random.default_rng(1)
    sparse = _reports(rng, (1, 2, 3), 5.0, phases=(0.01, 0.04, 0.07))  # 30 ms apart: nothing merges
    kept = truth_trajectory((1, 2, 3), sparse, 0.2, 4.8, min_step_s=0.0)
    assert kept.t.size == 3 * 46 + 2
    np.testing.assert_array_equal(truth_trajectory((1, 2, 3), sparse, 0.2, 4.8).t, kept.t)
    crowded = _reports(rng, tuple(range(100)), 5.0)
    full = truth_trajectory(tuple(range(100)), crowded, 0.2, 4.8, min_step_s=0.0)
    merged = truth_trajectory(tuple(range(100)), crowded, 0.2, 4.8)
    assert full.t.size > 4000  # every report time of 100 robots
    assert merged.t.size <= 4.6 / 0.005 + 2
    assert np.min(np.diff(merged.t[:-1])) >= 0.005 - 1e-12  # the run's end stays, however close
    assert merged.t[0] == 0.0 and merged.t[-1] == full.t[-1]


def test_the_log_read_in_one_pass_gives_the_live_summary(lab, tmp_path):
    """synthesize_log writes what the live digest saw; reading it back in one pass gives its summary."""
    from fleet.log.reader import FleetLog, read_log
    from fleet.log.recorder import read_messages
    from fleet.run.virtual import synthesize_log

    path = synthesize_log(tmp_path / "run.mcap", lab, duration_s=8.0)
    streamed = read_log(path, keep_messages=False)
    in_memory = FleetLog(read_messages(path))
    assert streamed.summary() == in_memory.summary()
    assert not streamed.messages and in_memory.messages
    digest = streamed.digest()
    live = run_virtual(lab, duration_s=8.0, t_start=1.7e9, transport_latency_s=0.0004).summary("realtime")
    from_log = digest.summary(lab.name, "realtime")
    for key in ("max_error", "min_error", "final_error", "worst_margin", "settling_time_s", "samples", "violations"):
        assert from_log[key] == live[key], key


def test_digest_memory_does_not_grow_with_the_run(lab):
    """Per robot, the aligner holds about one report period and the state counter a few stamps,
    whatever the run's length: the run's history is not kept."""
    stamps = {rid: [] for rid in lab.robot_ids}

    class StateStamps:  # an independent record of every state stamp the controller received
        def received(self, item):
            where = parse_robot_topic(item.key)
            if where is not None and where[2] == wire.STATE:
                stamps[where[1]].append(wire.decode_state(item.payload).stamp)

        def __getattr__(self, name):
            return lambda *a, **k: None

    long = run_virtual(lab, duration_s=60.0, keep_trajectory=False, sink=StateStamps())
    digest = long.digest
    # during the run (before the summary's final reduction): one second of reports at most
    assert digest.reducer.samples > 500
    assert digest.aligner.held().max() <= 12
    assert len(digest._pending_stamps) <= 3 * 12
    stats = long.summary()["link"]
    assert digest.aligner.held().max() <= 12
    assert len(digest._pending_stamps) == 0
    t0, t_end = digest.window()
    for rid in lab.robot_ids:
        mine = np.asarray(stamps[rid])
        assert stats[str(rid)]["states_received"] == mine.size
        assert stats[str(rid)]["states_in_run"] == np.count_nonzero((mine >= t0) & (mine <= t_end)) > 580
    with pytest.raises(ValueError, match="keep_trajectory"):
        digest.trajectory()


@pytest.mark.parametrize("feed", ["add", "extend", "extend, read between"])
def test_quantiles_keep_every_stride_th_value_of_the_whole_run(feed):
    """The bounded sample is, whatever the pieces it is fed in, the values whose count is a
    multiple of a power-of-two stride (between CAP/2 and CAP of them), with the exact count,
    maximum and latest value."""
    from fleet.log.accounting import Quantiles

    q = Quantiles()
    n = 5 * Quantiles.CAP + 123
    values = np.arange(n, dtype=float)
    rng = np.random.default_rng(3)
    i = 0
    while i < n:
        piece = values[i:i + int(rng.integers(1, 700))].tolist()
        if feed == "add":
            for x in piece:
                q.add(x)
        else:
            q.extend(piece)
        i += len(piece)
        if feed == "extend, read between":  # a read takes the pending values in at any point
            assert (q.n, q.last) == (i, values[i - 1])
    kept = q.values
    stride = int(kept[1] - kept[0])
    assert stride == 8 and stride & (stride - 1) == 0
    np.testing.assert_array_equal(kept, values[::stride])
    assert Quantiles.CAP // 2 <= kept.size < Quantiles.CAP
    assert (q.n, q.max, q.last) == (n, n - 1.0, n - 1.0)
    q.extend([math.nan, -1.0])
    assert q.max == n - 1.0 and q.last == -1.0 and q.n == n + 2


def _aligner_reference(robot_ids, reports):
    """The aligner's intake one report at a time, in plain Python: what ``add_many`` must buffer."""
    index = {rid: k for k, rid in enumerate(robot_ids)}
    last, unwrap, prev, buf = {}, {}, {}, []
    for rid, stamp, x, y, theta in reports:
        k = index.get(rid)
        if k is None or stamp < last.get(k, -math.inf):
            continue
        last[k] = stamp
        if k in prev:
            jump = theta - prev[k]
            if jump > math.pi or jump < -math.pi:
                unwrap[k] = unwrap.get(k, 0.0) - 2.0 * math.pi * round(jump / (2.0 * math.pi))
        prev[k] = theta
        buf.append((k, stamp, x, y, theta + unwrap.get(k, 0.0)))
    return buf


def test_reports_taken_in_batches_are_each_robots_own_in_order():
    # batches with a robot's several reports, reports older than its newest, robots not in the
    # formation and headings across +-pi: the buffer is the one-by-one intake's, to the bit, by
    # robot in arrival order
    rng = np.random.default_rng(8)
    robots = (2, 5, 9)
    reports = []
    for i in range(400):
        rid = int(rng.choice([2, 5, 9, 9, 4]))
        stamp = 0.1 * i + (-1.0 if rng.random() < 0.1 else 0.0)  # some out of order
        reports.append((rid, stamp, float(rng.normal()), float(rng.normal()), float(rng.uniform(-math.pi, math.pi))))
    aligner = TruthAligner(robots)
    i = 0
    while i < len(reports):
        batch = reports[i:i + int(rng.integers(1, 30))]
        aligner.add_many(*zip(*batch))
        i += len(batch)
    got = np.frombuffer(aligner._buf, float).reshape(-1, 5)
    want = np.array(_aligner_reference(robots, reports))
    for k in range(len(robots)):
        np.testing.assert_array_equal(got[got[:, 0] == k], want[want[:, 0] == k])
    assert len(want) > 200 and np.ptp(want[:, 4]) > 4 * math.pi  # headings were unwrapped
    assert aligner.held().tolist() == np.bincount(want[:, 0].astype(int), minlength=3).tolist()


@pytest.mark.parametrize("starts", [(0.0, 0.013, 0.05), (0.0, 0.0, 0.0)])
def test_rows_reach_the_digest_as_the_robots_samples_do(lab, starts):
    """The digest takes an in-process TruthRows as its columns and a StateRows as its stamps; fed
    the robots' own samples instead (what a sink that does not take rows gets), it holds the same
    reports and state stamps, to the bit. (Perfect links: the states of one report instant are
    published together.)"""
    text = "\n".join(line for line in lab.source_text.splitlines() if not line.startswith(("  downlink", "  uplink")))
    lab = load_config_text(text)
    core = build_core(lab, lab.robot_ids, list(starts))
    items = []
    for k in range(30):
        for rid, kind, _, message in core.advance(0.1 * k + 0.05, encode=False):
            key = "" if rid is None else wire.robot_key(lab.fleet_id, rid, kind)
            items.append(Received(kind, key, 0.1 * k + 0.05, None, message))
    assert sum(item.tag == wire.TRUTHS for item in items) >= 30
    assert sum(item.tag == wire.STATES for item in items) == (30 if len(set(starts)) == 1 else 0)
    each = expand_rows(items)
    assert not any(item.tag in wire.ROWS_OF for item in each)
    assert sum(item.tag == wire.TRUTH for item in each) == sum(item.tag == wire.STATE for item in each) == 3 * 30
    digests = []
    for feed in (items, each, [i for item in items for i in expand_rows([item])]):
        digest = RunDigest(lab.fleet_id, lab.control, lab.controller.law, lab.runtime.max_state_age_s)
        digest.received_many(feed)
        digests.append((np.frombuffer(digest.aligner._buf, float), list(digest._pending_rows),
                        list(digest._pending_stamps)))
    assert digests[0][0].size == 5 * 3 * 30 and len(digests[0][1]) == 3 * 30
    for other in digests[1:]:
        np.testing.assert_array_equal(digests[0][0], other[0])
        assert digests[0][1:] == other[1:]


def test_a_sink_that_does_not_take_rows_gets_each_robots_truth():
    got = []

    class OneByOne:
        def received(self, item):
            got.append((item.tag, item.key, item.t, item.message))

    rows = wire.TruthRows([1, 2], ["k1", "k2"], 3.0, np.array([0.5, 1.5]), np.array([0.1, 0.2]),
                          np.array([0.0, 3.0]), np.array([0.2, 0.3]), np.array([0.0, -0.1]))
    before = Received(wire.STATE, "s1", 2.9, b"x")
    received_many_of(OneByOne())([before, Received(wire.TRUTHS, "", 3.1, None, rows)])
    assert got == [(wire.STATE, "s1", 2.9, None), (wire.TRUTH, "k1", 3.1, wire.Truth(3.0, 0.5, 0.1, 0.0, 0.2, 0.0)),
                   (wire.TRUTH, "k2", 3.1, wire.Truth(3.0, 1.5, 0.2, 3.0, 0.3, -0.1))]
