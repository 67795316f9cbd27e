"""fleet-log (fleet.cli.log, fleet.log.reader) on a real recorded lab run and on synthetic logs."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import REPO, _env, lab_raw, synthetic_lab_log, unique_fleet_id, write_config
from mcap.reader import make_reader

from fleet.cli import log as cli
from fleet.log import layout
from fleet.log.accounting import LINK_SETTLE_S
from fleet.log.reader import (
    POSE_IN_FRAME_SCHEMA,
    csv_name,
    info_dict,
    link_stats,
    quaternion_from_yaw,
    read_log,
)
from fleet.log.recorder import McapRecorder
from fleet.net import wire

PNG = b"\x89PNG\r\n\x1a\n"
NETWORK = {"downlink": {"delay_ms": 10, "jitter_ms": 5, "loss": 0.03},
           "uplink": {"delay_ms": 10, "jitter_ms": 5, "loss": 0.02}, "seed": 3}


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def truncated_copy(src: Path, dst: Path, fraction: float = 0.6) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def close(a, b, tol: float = 1e-9) -> bool:
    """Equal JSON values, floats within tol."""
    if isinstance(a, float) or isinstance(b, float):
        if a is None or b is None:
            return a is b
        return math.isclose(a, b, rel_tol=tol, abs_tol=tol)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(close(a[k], b[k], tol) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(close(x, y, tol) for x, y in zip(a, b))
    return a == b


# ---------------------------------------------------------------------- a real lab run


@pytest.fixture(scope="module")
def real_log(tmp_path_factory) -> Path:
    """A 3 s lab run of the real controller and agents over loopback Zenoh, recorded."""
    d = tmp_path_factory.mktemp("lab-run")
    cfg = write_config(d, network=NETWORK, fleet_id=unique_fleet_id("log"))
    log = d / "run.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli.controller", "--config", str(cfg), "--duration", "3",
         "--log", str(log), "--quiet"],
        cwd=REPO, env=_env(), capture_output=True, text=True, timeout=90)
    if proc.returncode != 0 or not log.exists():
        pytest.fail(f"controller run failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return log


@pytest.mark.process
def test_summary_equals_the_controllers_own(real_log, tmp_path, capsys):
    recorded = read_log(real_log).recorded_summary
    assert recorded is not None, "the controller attached no summary.json"
    code, out, err = run_cli(capsys, "summary", str(real_log))
    assert code == 0, err
    assert "truncated" not in err
    ours = json.loads(out)
    assert ours["mode"] == "realtime"
    assert close(ours, recorded), {k: (ours.get(k), recorded.get(k)) for k in recorded if ours.get(k) != recorded[k]}
    code, _, _ = run_cli(capsys, "summary", str(real_log), "--out", str(tmp_path / "s" / "summary.json"))
    assert code == 0
    assert json.loads((tmp_path / "s" / "summary.json").read_text()) == ours


@pytest.mark.process
def test_info_json_counts_and_link_statistics(real_log, capsys):
    code, out, err = run_cli(capsys, "info", str(real_log), "--json")
    assert code == 0, err
    info = json.loads(out)
    assert info["truncated"] is False
    assert info["config_name"] == "lab-triangle"
    assert info["software_version"]
    assert info["mode"] == "realtime"
    recorded = read_log(real_log).recorded_summary
    assert info["run"]["t0"] == recorded["t0"] and info["run"]["t_end"] == recorded["t_end"]
    counts = {c["topic"]: c["count"] for c in info["channels"]}
    assert counts["/controller/diagnostics"] == recorded["ticks"]
    assert set(info["robots"]) == {"1", "2", "3"}
    for rid, r in info["robots"].items():
        c = r["commands"]
        assert c["sent"] == recorded["link"][rid]["commands_sent"]
        assert counts[f"fleet/{info['fleet_id']}/robot/{rid}/cmd"] == c["sent"]
        assert 0.0 < c["delivered_fraction"] <= 1.0
        assert c["delivered"] + c["dropped"] + c["unseen"] >= c["sent"] - 1
        d = r["delay_s"]
        assert d["n"] == c["delivered"]
        # 10 +- 5 ms emulated one-way delay plus loopback Zenoh
        assert 0.003 < d["p50"] < 0.1 and d["p50"] <= d["p90"] <= d["p99"] <= d["max"]
        assert r["link_delay_s"]["p50"] <= d["p50"] + 1e-3
        assert r["states"]["received"] == recorded["link"][rid]["states_received"]
    code, out, _ = run_cli(capsys, "info", str(real_log))
    assert code == 0
    assert "Channels" in out and "lab-triangle" in out and "delay p50/p90/p99" in out


@pytest.mark.process
def test_plot_writes_the_figures(real_log, tmp_path, capsys):
    code, out, err = run_cli(capsys, "plot", str(real_log), "--out", str(tmp_path / "figs"))
    assert code == 0, err
    names = {Path(line).name for line in out.split()}
    assert {"trajectories.png", "distance_errors.png", "angle_errors.png", "link_timeline.png",
            "tick_lateness.png"} <= names
    for name in names:
        data = (tmp_path / "figs" / name).read_bytes()
        assert data[:8] == PNG and len(data) > 1000


@pytest.mark.process
def test_export_json_is_foxglove_readable(real_log, tmp_path, capsys):
    out_path = tmp_path / "export.mcap"
    code, _, err = run_cli(capsys, "export", str(real_log), "--format", "json", "--out", str(out_path))
    assert code == 0, err
    source = read_log(real_log)
    with open(out_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert all(ch.message_encoding == "json" for ch in summary.channels.values())
        topics: dict[str, int] = {}
        poses = []
        for schema, channel, message in reader.iter_messages():
            obj = json.loads(message.data)  # every message is JSON
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            if channel.topic.startswith("/robot/") and channel.topic.endswith("/pose"):
                assert schema.name == "foxglove.PoseInFrame" and schema.encoding == "jsonschema"
                assert json.loads(schema.data)["title"] == POSE_IN_FRAME_SCHEMA["title"]
                poses.append(obj)
        attachments = {a.name for a in reader.iter_attachments()}
    assert {"config.yaml", "summary.json"} <= attachments
    for topic, n in source.contents.counts.items():
        assert topics[topic] == n
    for rid in (1, 2, 3):
        assert topics[f"/robot/{rid}/pose"] == len(source.robots[rid].truth)
        assert topics[f"/robot/{rid}/odom"] == len(source.robots[rid].state)
    p = poses[0]
    assert p["frame_id"] == "world" and set(p["timestamp"]) == {"sec", "nsec"}
    q = p["pose"]["orientation"]
    assert math.isclose(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2, 1.0, rel_tol=1e-12)


@pytest.mark.process
def test_export_csv_one_file_per_channel(real_log, tmp_path, capsys):
    out_dir = tmp_path / "csv"
    code, _, err = run_cli(capsys, "export", str(real_log), "--format", "csv", "--out", str(out_dir))
    assert code == 0, err
    source = read_log(real_log)
    for topic in source.contents.channels:
        lines = (out_dir / csv_name(topic)).read_text().splitlines()
        assert len(lines) - 1 == source.contents.counts.get(topic, 0), topic
    diag = (out_dir / "controller.diagnostics.csv").read_text().splitlines()
    header = diag[0].split(",")
    assert {"log_time_s", "t", "t_run", "lateness_s", "distance_errors"} <= set(header)
    assert (out_dir / "link_events.csv").exists() and (out_dir / "config.yaml").exists()


@pytest.mark.process
def test_truncated_real_log_is_read_as_far_as_it_goes(real_log, tmp_path, capsys):
    # half the bytes: the tail after the last chunk holding a tick (stop rounds, summary,
    # indexes) can exceed 30 % of a 3 s log, depending on where the periodic chunk cuts fall
    cut = truncated_copy(real_log, tmp_path / "cut.mcap", 0.5)
    for argv in (["info", str(cut), "--json"], ["summary", str(cut)],
                 ["plot", str(cut), "--out", str(tmp_path / "p")],
                 ["export", str(cut), "--format", "json", "--out", str(tmp_path / "e.mcap")],
                 ["export", str(cut), "--format", "csv", "--out", str(tmp_path / "c")]):
        code, out, err = run_cli(capsys, *argv)
        assert code == 0, (argv, err)
        assert "truncated" in err, argv
    code, out, _ = run_cli(capsys, "summary", str(cut))
    s = json.loads(out)
    assert s["mode"] == "realtime" and s["duration_s"] < 3.0


# ---------------------------------------------------------------------- bad inputs


def test_not_an_mcap_and_missing_files_exit_2(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_text("hello, I am not a log\n")
    for argv in (["info", str(junk)], ["summary", str(junk)], ["plot", str(junk), "--out", str(tmp_path)],
                 ["export", str(junk), "--format", "csv", "--out", str(tmp_path / "c")],
                 ["info", str(tmp_path / "missing.mcap")], ["info", str(tmp_path)]):
        code, _, err = run_cli(capsys, *argv)
        assert code == 2, argv
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("fleet-log: error:"), err


@pytest.mark.process
def test_console_entry_not_an_mcap_exits_2(tmp_path):
    junk = tmp_path / "x.mcap"
    junk.write_bytes(b"\x00" * 64)
    proc = subprocess.run([sys.executable, "-m", "fleet.cli.log", "summary", str(junk)], cwd=REPO, env=_env(),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "not an MCAP file" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_usage_errors_exit_2(tmp_path, capsys):
    for argv in (["export", "x.mcap", "--format", "yaml", "--out", "y"], ["plot", "x.mcap"], []):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("fleet-log"), err


def test_log_without_config_cannot_be_summarised(tmp_path, capsys):
    path = tmp_path / "bare.mcap"
    with McapRecorder(path) as rec:
        rec.channel("fleet/x/robot/1/cmd", "fleet.Command", layout.CMD_SCHEMA)
        rec.write("fleet/x/robot/1/cmd", wire.encode_command(wire.Command(1, 1.0, 0.1, 0.0)), 1.0, 1.0)
    code, _, err = run_cli(capsys, "summary", str(path))
    assert code == 2 and "config.yaml" in err
    code, out, _ = run_cli(capsys, "info", str(path), "--json")  # info still works
    assert code == 0 and json.loads(out)["robots"]["1"]["commands"]["sent"] == 1


def test_json_records_orjson_refuses_are_still_read(tmp_path):
    """The JSON channels are parsed with orjson; what it refuses and the standard library reads
    (a NaN token, an integer past 64 bits: another tool's writer) is read all the same."""
    path = tmp_path / "json.mcap"
    with McapRecorder(path) as rec:
        rec.channel(layout.EVENTS_TOPIC, "fleet.Event", {"type": "object"}, layout.ENCODING_JSON)
        for line in (b'{"t": 1.0, "event": "a"}', b'{"t": NaN, "event": "b"}', b'{"t": 3.0, "event": "c", "n": %d}'
                     % 2**70, b'{"t": 4.0, "event": "d", "n": '):
            rec.write(layout.EVENTS_TOPIC, line, 1.0, 1.0)
    log = read_log(path)
    names = [e["event"] for _, e in log.events]
    assert names == ["a", "b", "c"] and log.undecodable == 1  # the cut record is counted, not read
    assert math.isnan(log.events[1][1]["t"]) and log.events[2][1]["n"] == 2**70


# ---------------------------------------------------------------------- synthetic logs


@pytest.fixture(scope="module")
def synthetic_log(tmp_path_factory) -> Path:
    return synthetic_lab_log(tmp_path_factory.mktemp("syn") / "syn.mcap", NETWORK, duration_s=6.0, chunk_size=16 * 1024)


def _independent_summary(path: Path) -> dict:
    """What fleet-log summary must find, from the raw channels with plain numpy: the run window
    of the start/stop events, the distance errors of the truth poses interpolated on the union
    of their stamps, the final poses, ticks, and distinct commands delivered over sent."""
    with open(path, "rb") as f:
        msgs = [(ch.topic, m.data) for _, ch, m in make_reader(f).iter_messages()]
    events = [json.loads(d) for t, d in msgs if t == "/controller/events"]
    t0 = next(e["t0"] for e in events if e["event"] == "start")
    t_end = next(e["t_end"] for e in reversed(events) if e["event"] == "stop")
    truth = {}
    for topic, data in msgs:
        if topic.endswith("/truth"):
            m = msgpack.unpackb(data)
            truth.setdefault(int(topic.split("/")[3]), []).append((m["stamp"], m["x"], m["y"]))
    grid = np.unique([t for rows in truth.values() for t, _, _ in rows] + [t0, t_end])
    grid = grid[(grid >= t0) & (grid <= t_end)]
    xy = {rid: np.column_stack([np.interp(grid, *zip(*[(t, r[k]) for t, *r in sorted(rows)]))
                                for k in (0, 1)]) for rid, rows in truth.items()}
    d_des = 1.0  # every edge of the lab triangle
    errors = np.column_stack([np.hypot(*(xy[i] - xy[j]).T) - d_des for i, j in ((1, 2), (1, 3), (2, 3))])
    sent, delivered, reported, latest = {}, set(), set(), -np.inf
    for topic, data in msgs:
        rid = topic.split("/")[3] if topic.startswith("fleet/") else None
        if topic.endswith("/cmd"):
            m = msgpack.unpackb(data)
            sent.setdefault((rid, m["seq"]), m["stamp"])
        elif topic.endswith("/link"):
            evs = msgpack.unpackb(data)["events"]
            delivered |= {(rid, e["seq"]) for e in evs if e["event"] == "delayed"}
            reported |= {(rid, e["seq"]) for e in evs if e["event"] in ("delayed", "dropped")}
            latest = max([latest, *(e["t"] for e in evs)])
    # in flight: sent within LINK_SETTLE_S of the newest link event, fate not reported yet
    sent = {c for c, stamp in sent.items() if c in reported or stamp <= latest - LINK_SETTLE_S}
    return {"max_error": errors.max(axis=0), "min_error": errors.min(axis=0), "final_error": errors[-1],
            "final_xy": np.array([xy[rid][-1] for rid in (1, 2, 3)]), "duration_s": t_end - t0,
            "ticks": sum(1 for t, _ in msgs if t == "/controller/diagnostics"),
            "delivery_ratio": len(delivered & sent) / len(sent)}


def test_synthetic_log_summary_matches_an_independent_computation(synthetic_log, capsys):
    code, out, err = run_cli(capsys, "summary", str(synthetic_log))
    assert code == 0, err
    summary = json.loads(out)
    expected = _independent_summary(synthetic_log)
    for key in ("max_error", "min_error", "final_error"):
        np.testing.assert_allclose(summary[key], expected[key], rtol=0, atol=1e-9, err_msg=key)
    np.testing.assert_allclose(np.array(summary["final_state"])[:, :2], expected["final_xy"], rtol=0, atol=1e-9)
    assert summary["duration_s"] == pytest.approx(expected["duration_s"], abs=1e-9)
    assert summary["ticks"] == expected["ticks"] == 60
    assert summary["delivery_ratio"] == pytest.approx(expected["delivery_ratio"], abs=1e-12)
    assert 0.9 < summary["delivery_ratio"] < 1.0  # 3 % downlink loss
    assert summary == read_log(synthetic_log).recorded_summary  # and the log's own attachment agrees


def test_a_log_read_without_summarising_has_the_same_statistics_and_summary(synthetic_log):
    """info reads without aligning the ground truth: the same link statistics and run window;
    asked for the summary all the same, the log is read again and gives the same one."""
    quick, full = read_log(synthetic_log, keep_messages=False, summarise=False), read_log(synthetic_log,
                                                                                        keep_messages=False)
    assert quick.digest(ground_truth=False).reducer is None and full.digest().reducer.samples > 0
    assert info_dict(quick) == info_dict(full)
    assert quick.summary() == full.summary() == read_log(synthetic_log).recorded_summary


def test_truncated_synthetic_log(synthetic_log, tmp_path, capsys):
    cut = truncated_copy(synthetic_log, tmp_path / "cut.mcap", 0.5)
    code, out, err = run_cli(capsys, "info", str(cut), "--json")
    assert code == 0 and "truncated" in err
    info = json.loads(out)
    assert info["truncated"] is True and info["messages"] > 0


def _link_log(path: Path, events: list[dict], cmd_stamps: dict[int, float]) -> Path:
    raw = lab_raw()
    import yaml

    with McapRecorder(path, config_text=yaml.safe_dump(raw)) as rec:
        key, lkey = wire.cmd_key("lab", 1), wire.link_key("lab", 1)
        rec.channel(key, "fleet.Command", layout.CMD_SCHEMA)
        rec.channel(lkey, "fleet.LinkBatch", layout.LINK_BATCH_SCHEMA)
        for seq, t in cmd_stamps.items():
            rec.write(key, wire.encode_command(wire.Command(seq, t, 0.1, 0.0)), t, t)
        rec.write(lkey, wire.encode_link_batch(1, 20.0, events), 20.0, 20.0)
    return path


def test_link_stats_from_events(tmp_path):
    stamps = {1: 10.0, 2: 10.1, 3: 10.2, 4: 10.3, 5: 10.4}
    events = [
        {"t": 10.0, "event": "delayed", "seq": 1, "delay": 0.010},
        {"t": 10.1, "event": "delayed", "seq": 2, "delay": 0.200},
        {"t": 10.2, "event": "dropped", "seq": 3},
        {"t": 10.3, "event": "delayed", "seq": 4, "delay": 0.010},
        {"t": 10.3, "event": "delayed", "seq": 4, "delay": 0.020},  # a duplicate copy
        {"t": 10.011, "event": "delivered", "seq": 1}, {"t": 10.011, "event": "executed", "seq": 1},
        {"t": 10.311, "event": "delivered", "seq": 4}, {"t": 10.311, "event": "executed", "seq": 4},
        {"t": 10.301, "event": "delivered", "seq": 2}, {"t": 10.301, "event": "stale", "seq": 2},
        {"t": 10.321, "event": "delivered", "seq": 4}, {"t": 10.321, "event": "duplicate", "seq": 4},
        {"t": 12.4, "event": "watchdog", "seq": 4},
    ]
    log = read_log(_link_log(tmp_path / "l.mcap", events, stamps))
    st = link_stats(log)[1]
    assert (st.sent, st.seen, st.unseen, st.dropped, st.delivered) == (5, 4, 1, 1, 3)
    assert (st.executed, st.stale, st.duplicate, st.reordered, st.watchdog) == (2, 1, 1, 1, 1)
    assert st.delivered_fraction == pytest.approx(0.6) and st.dropped_fraction == pytest.approx(0.2)
    np.testing.assert_allclose(sorted(st.delivered_series[:, 1]), [0.011, 0.011, 0.201], atol=1e-9)
    assert st.delay["p50"] == pytest.approx(0.011, abs=1e-9)
    assert st.link_delay["n"] == 4


def test_link_counts_kept_as_they_come_are_those_of_the_flags():
    """sent, delivered, dropped, seen and the state counts, kept as each flag is set, equal the
    counts of the per-seq flags (their definition) after any order of commands and events:
    duplicates, deliveries before the command is logged, drops of delivered seqs, bad seqs."""
    from fleet.log.accounting import LinkAccount

    rng = np.random.default_rng(11)
    acc = LinkAccount(1)
    names = ["delayed", "dropped", "delivered", "executed", "state_delayed", "state_dropped", "rejected"]
    for step in range(400):
        if rng.random() < 0.3:
            seq = int(rng.integers(-1, 60))
            acc.on_command(seq, 0.1 * seq)
        else:
            events = [{"t": 0.1 * step, "event": str(rng.choice(names)), "seq": int(rng.integers(-1, 60)),
                       "delay": 0.01} for _ in range(int(rng.integers(0, 6)))]
            acc.on_events(events)
        cmd = np.frombuffer(bytes(acc._cmd), np.uint8)  # copies: the flags must stay free to grow
        state = np.frombuffer(bytes(acc._state), np.uint8)
        assert acc.sent == np.count_nonzero(cmd & 1)
        assert acc.delivered == np.count_nonzero((cmd & 3) == 3)
        assert acc.dropped == np.count_nonzero(cmd & 4)
        assert acc.seen == np.count_nonzero(cmd & 6) + acc.rejected
        assert acc.states_reported == np.count_nonzero(state & 3)
        assert acc.states_delivered == np.count_nonzero(state & 1)
    assert acc.sent > 20 and acc.delivered > 10 and acc.dropped > 10 and acc.states_reported > 20


def test_quaternion_from_yaw():
    for theta in (0.0, 0.3, -2.0, math.pi):
        q = quaternion_from_yaw(theta)
        assert math.isclose(2 * math.atan2(q["z"], q["w"]), theta, abs_tol=1e-12)
        assert q["x"] == q["y"] == 0.0


def test_export_of_synthetic_log_round_trips_payloads(synthetic_log, tmp_path, capsys):
    out_path = tmp_path / "e.mcap"
    assert cli.main(["export", str(synthetic_log), "--format", "json", "--out", str(out_path)]) == 0
    capsys.readouterr()
    source = {(m.topic, m.sequence): m for m in read_log(synthetic_log).messages}
    with open(out_path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            original = source.get((channel.topic, message.sequence))
            if original is None or original.encoding != "msgpack":
                continue
            assert json.loads(message.data) == msgpack.unpackb(original.data, raw=False)


@pytest.mark.process
def test_export_foxglove_of_a_real_lab_run(real_log, tmp_path, capsys):
    """The Foxglove view of a real run's log: every channel has a JSON Schema, one scene per
    tick, every message JSON with its schema's required fields (tests/test_foxglove_view.py)."""
    from test_foxglove_view import SCHEMAS, check

    out = tmp_path / "view.mcap"
    code, stdout, err = run_cli(capsys, "export", str(real_log), "--format", "foxglove", "--out", str(out))
    assert code == 0, err
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(ch.topic, json.loads(m.data)) for _, ch, m in reader.iter_messages(log_time_order=False)]
    assert {ch.topic for ch in summary.channels.values()} == set(SCHEMAS)
    assert all(ch.schema_id and summary.schemas[ch.schema_id].encoding == "jsonschema"
               for ch in summary.channels.values())
    ticks = read_log(real_log).recorded_summary["ticks"]
    assert sum(1 for topic, _ in messages if topic == "/fleet/scene") == ticks == 30
    for topic, msg in messages:
        check(SCHEMAS[topic], msg)


@pytest.mark.parametrize("record", [
    b'{"tick": 3, "lateness_s": 0.002, "missed": 0, "compute_s": 0.001, "saturated": [true, false],'
    b' "state_ages": [0.05, null], "foreign_ctl": {}, "distance_errors": [1.0, 2.0], "poses": [[0, 1, 2]]}',
    b'{"tick": 4, "saturated": "not a list", "extra": {"deep": [1, {"x": null}]}}',
    b'{"lateness_s": NaN, "tick": 5}',  # not JSON: the standard library's reading (NaN) stays
    b'{"tick": 123456789012345678901234567890}',
    b'[1, 2]', b'{}',
])
def test_the_diagnostics_fields_the_digest_reads_are_the_whole_records(record):
    import json

    from fleet.log.reader import FleetLog, _DiagnosticsFields

    whole = json.loads(record)
    fields = FleetLog(keep_messages=False)._diagnostics_fields(record)
    if isinstance(whole, dict):  # what the digest reads (dict.get: absent is None)
        for name in _DiagnosticsFields.__struct_fields__:
            a, b = fields.get(name), whole.get(name)
            assert a == b or (a != a and b != b), name
    else:
        assert fields == whole
