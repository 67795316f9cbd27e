"""The Foxglove view (fleet.log.foxglove): its builders, the export of a log (fleet-log export
--format foxglove), fleet-sim's run.mcap, and that the live path and the export are one.

No process, no server: virtual-time runs and synthetic logs. The live server itself is tested
in tests/test_live.py.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import lab_raw
from mcap.reader import make_reader
from numpy.testing import assert_allclose

from fleet.cli import log as log_cli
from fleet.cli import sim as sim_cli
from fleet.config import parse_config
from fleet.log import foxglove as fx
from fleet.log.layout import DIAGNOSTICS_TOPIC
from fleet.log.reader import read_log
from fleet.log.recorder import McapRecorder, read_messages
from fleet.log.runlog import McapRunLog, Tee
from fleet.log.viewfile import ViewFile, ViewFileSink
from fleet.run.virtual import run_virtual, synthesize_log

NETWORK = {"downlink": {"delay_ms": 10, "jitter_ms": 5, "loss": 0.05},
           "uplink": {"delay_ms": 10, "jitter_ms": 5, "loss": 0.05}, "seed": 4}
SCHEMAS = dict(fx.VIEW_CHANNELS)


def lab_config(**top):
    raw = lab_raw()
    raw["network"] = NETWORK
    raw.update(top)
    text = yaml.safe_dump(raw, sort_keys=False)
    return parse_config(yaml.safe_load(text), text)


def read_view(path: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log time ns, data) of every message, in file order."""
    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]


_TYPES = {"number": (int, float), "integer": (int,), "string": (str,), "boolean": (bool,), "array": (list,),
          "object": (dict,), "null": (type(None),)}


def check(schema: dict, value, path: str = "$") -> None:
    """``value`` has the schema's type and, recursively, every field its schemas require."""
    kinds = schema.get("type")
    if kinds is not None:
        kinds = [kinds] if isinstance(kinds, str) else kinds
        ok = any(isinstance(value, _TYPES[k]) and not (k in ("number", "integer") and isinstance(value, bool))
                 for k in kinds)
        assert ok, f"{path}: {value!r} is not {kinds}"
    if "enum" in schema:
        assert value in schema["enum"], f"{path}: {value!r} not in {schema['enum']}"
    if isinstance(value, dict):
        missing = set(schema.get("required", ())) - set(value)
        assert not missing, f"{path}: missing {sorted(missing)}"
        for k, sub in schema.get("properties", {}).items():
            if k in value:
                check(sub, value[k], f"{path}.{k}")
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            check(schema["items"], item, f"{path}[{i}]")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One virtual lab run recorded twice: as a run log, and as its view (the live path's sink)."""
    d = tmp_path_factory.mktemp("view")
    config = lab_config()
    with McapRecorder(d / "run.mcap", metadata={"mode": "realtime"}, config_text=config.source_text,
                      flush_interval_s=None) as rec:
        log = McapRunLog(rec, config.fleet_id, config.robot_ids)
        with ViewFile(d / "live.mcap") as vf:
            run = run_virtual(config, duration_s=6.0, sink=Tee(log, ViewFileSink(fx.FleetView.from_config(config), vf)),
                              t_start=1.7e9)
    return d, config, run


def test_export_of_a_log_is_the_live_path_byte_for_byte(recorded, tmp_path, capsys):
    """The sink path (what the live server publishes, tick by tick) and fleet-log export of the
    same run's log write the same messages: topic, time and JSON bytes."""
    d, config, run = recorded
    out = tmp_path / "export.mcap"
    assert log_cli.main(["export", str(d / "run.mcap"), "--format", "foxglove", "--out", str(out)]) == 0
    assert "messages on 5 channels" in capsys.readouterr().out
    live, exported = read_view(d / "live.mcap"), read_view(out)
    assert len(live) == len(exported) > 0
    assert live == exported
    scenes = [m for m in exported if m[0] == fx.SCENE_TOPIC]
    assert len(scenes) == run.ticks == 60


def test_export_channels_have_schemas_and_messages_match_them(recorded, tmp_path):
    d, config, run = recorded
    out = tmp_path / "view.mcap"
    assert log_cli.main(["export", str(d / "run.mcap"), "--format", "foxglove", "--out", str(out)]) == 0
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert {ch.topic for ch in summary.channels.values()} == set(SCHEMAS)
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        assert ch.schema_id != 0 and ch.message_encoding == "json" and schema.encoding == "jsonschema"
        assert json.loads(schema.data) == SCHEMAS[ch.topic] and schema.name == SCHEMAS[ch.topic]["title"]
    messages = read_view(out)
    diags = read_messages(d / "run.mcap").topic(DIAGNOSTICS_TOPIC)
    counts = {t: sum(1 for m in messages if m[0] == t) for t in SCHEMAS}
    assert counts[fx.SCENE_TOPIC] == counts[fx.EDGE_ERRORS_TOPIC] == counts[fx.LINKS_TOPIC] == len(diags) == run.ticks
    assert counts[fx.LOG_TOPIC] >= 2  # start and stop at least
    for topic, _, data in messages:
        check(SCHEMAS[topic], json.loads(data))
    # the per-edge errors and bounds are the diagnostics' own
    edges = [json.loads(m[2]) for m in messages if m[0] == fx.EDGE_ERRORS_TOPIC]
    for msg, diag in zip(edges, diags):
        rec = diag.decode()
        assert [e["error"] for e in msg["edges"]] == rec["distance_errors"]
        assert [e["upper"] for e in msg["edges"]] == rec["alpha_upper"]
        assert [e["lower"] for e in msg["edges"]] == [-a for a in rec["alpha_lower"]]
        assert [e["edge"] for e in msg["edges"]] == ["1-2", "1-3", "2-3"]
    levels = {json.loads(m[2])["name"]: json.loads(m[2])["level"] for m in messages if m[0] == fx.LOG_TOPIC}
    assert levels["start"] == fx.LOG_LEVELS["INFO"] and levels["stop"] == fx.LOG_LEVELS["INFO"]


def test_scene_arrows_are_the_poses_the_law_ran_on_and_the_truth(recorded):
    d, config, _ = recorded
    contents = read_messages(d / "run.mcap")
    diags = [m.decode() for m in contents.topic(DIAGNOSTICS_TOPIC)]
    assert all(len(rec["poses"]) == 3 for rec in diags)  # the new diagnostics field
    scenes = [json.loads(m[2]) for m in read_view(d / "live.mcap") if m[0] == fx.SCENE_TOPIC]
    for scene, rec in zip(scenes, diags):
        entities = {e["id"]: e for e in scene["entities"]}
        assert set(entities) == {"robot/1", "robot/2", "robot/3", "edges", "desired"}
        for k, rid in enumerate(config.robot_ids):
            truth_arrow, arrow = entities[f"robot/{rid}"]["arrows"]
            x, y, theta = rec["poses"][k]
            p, q = arrow["pose"]["position"], arrow["pose"]["orientation"]
            assert (p["x"], p["y"]) == (x, y)
            assert_allclose(2 * math.atan2(q["z"], q["w"]), theta, atol=1e-12)
            assert truth_arrow["color"]["a"] < arrow["color"]["a"] == 1.0
        # one line list of the edges on fresh states, coloured per point by margin; one of the stale ones, grey
        lines = entities["edges"]["lines"]
        stale = rec["stale_edges"]
        fresh_margins = [m for m, st in zip(rec["edge_margin"], stale) if not st]
        by_width = {line["thickness"]: line for line in lines}
        assert len(by_width) == len(lines) and set(by_width) <= {fx.EDGE_THICKNESS, fx.STALE_EDGE_THICKNESS}
        if fresh_margins:
            line = by_width[fx.EDGE_THICKNESS]
            assert line["colors"][::2] == line["colors"][1::2] == [fx.margin_color(m) for m in fresh_margins]
            assert len(line["points"]) == 2 * len(fresh_margins)
        if any(stale):
            line = by_width[fx.STALE_EDGE_THICKNESS]
            assert line["colors"] == [] and line["color"] == fx.margin_color(None)
            assert len(line["points"]) == 2 * sum(stale)


def test_a_large_formation_labels_the_edges_closest_to_a_bound():
    """Every edge of the lab is labelled with its error; of 197, the 12 with the smallest
    margins (an edge of unknown error or margin after them), each line still coloured, the
    stale ones thin and grey."""
    from fleet.config import load_config

    config = load_config(Path(__file__).resolve().parents[1] / "configs" / "grid100.yaml")
    view = fx.FleetView.from_config(config)
    m = len(config.formation.edges)
    rng = np.random.default_rng(2)
    margins = rng.uniform(0.05, 1.0, m).tolist()
    errors = rng.normal(0.0, 0.1, m).tolist()
    margins[5], errors[7] = None, None
    stale = [k in (3, 40) for k in range(m)]
    diag = {"t": 1.0, "poses": config.initial_poses().tolist(), "edge_margin": margins, "distance_errors": errors,
            "stale_edges": stale}
    edges = next(e for e in view.scene(fx.foxglove_time(1.0), diag)["entities"] if e["id"] == "edges")
    fresh, thin = edges["lines"]
    assert len(fresh["points"]) == 2 * (m - 2) and fresh["thickness"] == fx.EDGE_THICKNESS
    assert fresh["colors"][::2] == [fx.margin_color(margins[k]) for k in range(m) if not stale[k]]
    a, b = view.edge_index[40]
    assert thin["thickness"] == fx.STALE_EDGE_THICKNESS and thin["color"] == fx.margin_color(None)
    assert thin["points"][2:] == [{"x": diag["poses"][i][0], "y": diag["poses"][i][1], "z": 0.0} for i in (a, b)]
    assert len(edges["texts"]) == fx.EDGE_LABELS_MAX
    order = sorted((k for k in range(m) if margins[k] is not None and errors[k] is not None), key=lambda k: margins[k])
    assert [t["text"] for t in edges["texts"]] == [f"{errors[k]:+.3f}" for k in sorted(order[:12])]


def test_the_views_diagnostics_are_the_full_records_fields():
    """The view's sinks build the tick record with only the fields the view reads: each is the
    full record's value (the export of a log, which has the full records, gives the same view)."""
    from fleet.run.protocol import VIEW_DIAGNOSTICS

    ticks = []
    run_virtual(lab_config(), duration_s=1.0, on_tick=ticks.append)
    for record in ticks:
        full, view = record.diagnostics(), record.diagnostics(view=True)
        assert tuple(view) == VIEW_DIAGNOSTICS and view == {k: full[k] for k in VIEW_DIAGNOSTICS}
        assert "rigidity_eig" in full and "rigidity_eig" not in view


def test_margin_colours_run_green_yellow_red():
    assert fx.margin_color(1.0) == {"r": 0.0, "g": 1.0, "b": 0.0, "a": 1.0}
    assert fx.margin_color(0.5) == {"r": 1.0, "g": 1.0, "b": 0.0, "a": 1.0}
    assert fx.margin_color(0.0) == fx.margin_color(-0.3) == {"r": 1.0, "g": 0.0, "b": 0.0, "a": 1.0}
    assert fx.margin_color(None)["r"] == fx.margin_color(float("nan"))["g"]  # grey: unknown


@pytest.mark.parametrize("mirror", [False, True])
def test_desired_shape_is_fitted_around_the_centroid(mirror):
    shape = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 0.8]])
    ang = 0.7
    rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    placed = (shape * (1.0, -1.0 if mirror else 1.0)) @ rot.T + (3.0, -2.0)
    assert_allclose(fx.fit_shape(shape, placed), placed, atol=1e-12)
    noisy = placed + np.array([[0.05, 0.0], [0.0, -0.05], [-0.05, 0.05]])
    fit = fx.fit_shape(shape, noisy)
    assert_allclose(fit.mean(axis=0), noisy.mean(axis=0), atol=1e-12)
    d = np.linalg.norm(fit[:, None] - fit[None], axis=-1)
    assert_allclose(d, np.linalg.norm(shape[:, None] - shape[None], axis=-1), atol=1e-12)  # rigid


def _diag(t: float, ages, lost=()) -> dict:
    return {"t": t, "t_run": t, "tick": int(t * 10), "lateness_s": 0.0, "missed": 0, "state_ages": list(ages),
            "lost": list(lost), "distance_errors": [0.0, 0.0, 0.0], "edge_margin": [1.0, 1.0, 1.0]}


def test_not_following_and_back_are_log_lines():
    view = fx.FleetView("lab", [1, 2, 3], [[1, 2], [1, 3], [2, 3]], np.zeros((3, 2)), max_state_age_s=1.0)
    logs = lambda msgs: [(m.message["name"], m.message["level"], m.message["message"])  # noqa: E731
                         for m in msgs if m.topic == fx.LOG_TOPIC]
    assert logs(view.tick(_diag(1.0, [0.1, 0.1, 0.1]))) == []
    assert logs(view.tick(_diag(1.1, [0.1, 1.2, 0.1]))) == [
        ("not_following", fx.LOG_LEVELS["WARNING"],
         "robot 2 not following: newest state 1.20 s old (runtime.max_state_age_s = 1 s)")]
    assert logs(view.tick(_diag(1.2, [0.1, 1.3, 0.1]))) == []  # said once
    assert [n for n, _, _ in logs(view.tick(_diag(1.3, [0.1, 0.05, 0.1])))] == ["following"]
    assert logs(view.tick(_diag(1.4, [0.1, 0.1, 5.0], lost=[3]))) == []  # a lost robot has its own event
    links = view.tick(_diag(1.5, [0.1, 0.1, 0.1]), [fx.LINKS_TOPIC])
    assert [m.topic for m in links] == [fx.LINKS_TOPIC]  # only what was asked for


def test_a_robot_obeying_another_controller_is_not_following_once():
    """The diagnostics' foreign_ctl makes a robot not following whatever its state age; the
    not_following and following run events add no second line (the ticks already say it)."""
    view = fx.FleetView("lab", [1, 2, 3], [[1, 2], [1, 3], [2, 3]], np.zeros((3, 2)), max_state_age_s=1.0)
    logs = lambda msgs: [(m.message["name"], m.message["message"])  # noqa: E731
                         for m in msgs if m.topic == fx.LOG_TOPIC]
    assert logs(view.tick({**_diag(1.0, [0.1, 0.1, 0.1]), "foreign_ctl": {"3": "abc"}})) == [
        ("not_following", "robot 3 not following: its reports show controller abc, not this one")]
    assert view.robots[3].following is False
    assert view.event({"t": 1.0, "event": "not_following", "robot": 3, "message": "x"}) == []
    assert view.event({"t": 1.2, "event": "following", "robot": 3}) == []
    assert [n for n, _ in logs(view.tick({**_diag(1.1, [0.1, 0.1, 0.1]), "foreign_ctl": {}}))] == ["following"]


def test_events_become_log_lines_with_levels():
    view = fx.FleetView("lab", [1, 2, 3], [[1, 2], [1, 3], [2, 3]], np.zeros((3, 2)))
    cases = {
        "barrier_breach": ({"t_run": 4.2, "edges": [[1, 2]], "margins": [-0.02]}, "WARNING",
                           "barrier breach on edge 1-2 at t = 4.20 s (margin -0.020)"),
        "agent_lost": ({"robot": 2, "policy": "stop", "state_age_s": 0.3, "edges": [[1, 2], [2, 3]]}, "ERROR",
                       "robot 2 lost (its agent's liveliness token went away; policy stop; newest state 0.30 s "
                       "old); edges 1-2, 2-3"),
        "fault": ({"reason": "agent_lost", "message": "robot 2 lost"}, "ERROR", "fault (agent_lost): robot 2 lost"),
        "agent_rejoined": ({"robot": 2}, "INFO", "robot 2 rejoined"),
    }
    for name, (fields, level, text) in cases.items():
        (msg,) = view.event({"t": 1.7e9 + 1.5, "event": name, **fields})
        assert msg.topic == fx.LOG_TOPIC and msg.t == 1.7e9 + 1.5
        assert (msg.message["name"], msg.message["level"], msg.message["message"]) == (name, fx.LOG_LEVELS[level], text)
        assert msg.message["timestamp"] == {"sec": 1_700_000_001, "nsec": 500_000_000}
        check(fx.LOG_SCHEMA, msg.message)


@pytest.mark.process
@pytest.mark.parametrize("links", ["lossy", "perfect"])
def test_the_view_a_child_process_writes_is_the_one_written_in_process(tmp_path, links):
    """fleet-sim's view file, built in a child process from the loop's records, is byte for byte
    the file the in-process sink writes for the same run. (The child takes a report instant's
    truths, and on perfect links its states, as one record each; the in-process sink gets each
    robot's own samples.)"""
    from fleet.log.viewfile import ViewFileProcess

    config = lab_config() if links == "lossy" else lab_config(network=None)
    with ViewFile(tmp_path / "here.mcap", {"mode": "sampled"}, config.source_text) as vf:
        run_virtual(config, duration_s=4.0, sink=ViewFileSink(fx.FleetView.from_config(config), vf))
    with ViewFileProcess(fx.FleetView.from_config(config), tmp_path / "child.mcap", {"mode": "sampled"},
                         config.source_text) as sink:
        run_virtual(config, duration_s=4.0, sink=sink)
    here, child = (tmp_path / "here.mcap").read_bytes(), (tmp_path / "child.mcap").read_bytes()
    assert child == here and sum(1 for m in read_view(tmp_path / "child.mcap") if m[0] == fx.SCENE_TOPIC) == 40


def test_view_batches_go_by_marshal_and_by_pickle_for_what_marshal_cannot_write():
    from fractions import Fraction

    from fleet.log.viewfile import _pack, _unpack

    plain = [(3, {"t": 1.5, "event": "stop", "robots": [1, 2], "margin": None}), (0, [(1, b"\x80", None)]),
             (1, "fleet/f/robot/2/link", 1.5, None, 4, (2, 1.5, [("delayed", 1.4, 6, 0.03)], {0: {"ctl": None}}))]
    odd = [(3, {"t": 1.5, "event": "note", "value": Fraction(1, 4)})]
    assert _pack(plain)[:1] == b"M" and _unpack(_pack(plain)) == plain
    assert _pack(odd)[:1] == b"P" and _unpack(_pack(odd)) == odd


@pytest.mark.process
def test_a_view_process_that_cannot_write_fails_the_run_with_its_reason(tmp_path):
    from fleet.log.viewfile import ViewFileProcess

    config = lab_config()
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(OSError, match="run.mcap: File exists"):  # its folder is a file
        with ViewFileProcess(fx.FleetView.from_config(config), tmp_path / "file" / "run.mcap") as sink:
            run_virtual(config, duration_s=20.0, sink=sink)


def _ctrl_c_as_a_terminal_has_it() -> None:
    """In the child, before Python starts: SIGINT's default action, so Python installs its
    KeyboardInterrupt handler (a job started in the background by a non-interactive shell, as a
    CI runner may start the suite, inherits SIGINT ignored, and so would fleet-sim)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.process
def test_an_interrupted_fleet_sim_leaves_a_whole_view_file(tmp_path):
    """Ctrl-C reaches the whole process group; the view's child leaves it to fleet-sim, which
    ends the run and has the child finish the file: one line, exit 130, a complete MCAP."""
    import signal
    import subprocess
    import sys
    import time

    from fleet.log.mcapscan import scan_mcap

    out = tmp_path / "sim"
    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli.sim", "--config", str(repo / "configs" / "grid100.yaml"),
                             "--mode", "sampled", "--no-figures", "--quiet", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_ctrl_c_as_a_terminal_has_it)
    view = out / sim_cli.VIEW_FILE
    deadline = time.monotonic() + 60
    while (not view.exists() or view.stat().st_size < 200_000) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)  # until the run is well under way
    assert proc.poll() is None, proc.stderr.read()
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: parent and children
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "fleet-sim: error: interrupted"
    assert "Traceback" not in err  # one line: no child of it died of the signal
    counted = type("Count", (), {n: (lambda self, *a: None) for n in
                                 ("header", "schema", "channel", "message", "attachment", "metadata_record")})()
    assert scan_mcap(view, counted).complete


@pytest.mark.process
def test_fleet_sim_sampled_writes_its_view(tmp_path, capsys):
    out = tmp_path / "sim"
    cfg = tmp_path / "lab.yaml"
    raw = lab_raw()
    raw["network"] = NETWORK
    cfg.write_text(yaml.safe_dump(raw))
    assert sim_cli.main(["--config", str(cfg), "--mode", "sampled", "--duration", "2", "--no-figures",
                         "--quiet", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    messages = read_view(out / sim_cli.VIEW_FILE)
    assert sum(1 for m in messages if m[0] == fx.SCENE_TOPIC) == summary["ticks"] == 20
    for topic, _, data in messages:
        check(SCHEMAS[topic], json.loads(data))


def test_export_needs_a_log_with_its_configuration(tmp_path, capsys):
    bare = tmp_path / "bare.mcap"
    synthesize_log(bare, lab_config(), duration_s=1.0)
    code = log_cli.main(["export", str(bare), "--format", "foxglove", "--out", str(tmp_path)])
    assert code == 2 and "is a folder" in capsys.readouterr().err
    with McapRecorder(tmp_path / "noconfig.mcap", metadata={}) as rec:
        McapRunLog(rec, "lab", [1, 2, 3])
    code = log_cli.main(["export", str(tmp_path / "noconfig.mcap"), "--format", "foxglove",
                         "--out", str(tmp_path / "x.mcap")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "config.yaml" in err, err
    assert read_log(bare).config is not None


def _leaves(node):
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def _resolve(message: dict, path: str):
    """The value of a Plot panel field path (``edges[0].error``) in a message."""
    value = message
    for part in path.split("."):
        name, *index = part.replace("]", "").split("[")
        value = value[name]
        for i in index:
            value = value[int(i)]
    return value


def test_the_shipped_layout_shows_what_the_view_publishes(recorded):
    """configs/foxglove-layout.json: every panel placed, the 3D panel on the scene topic, the Log
    panel on the log topic, every plotted path a number in the view's messages."""
    d, _, _ = recorded
    layout = json.loads((Path(__file__).resolve().parents[1] / "configs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    assert sorted(_leaves(layout["layout"])) == sorted(panels)
    assert {pid.split("!")[0] for pid in panels} == {"3D", "Plot", "Log"}
    assert panels["3D!formation"]["topics"] == {fx.SCENE_TOPIC: {"visible": True}}
    assert panels["Log!events"]["topicToRender"] == fx.LOG_TOPIC
    last = {topic: json.loads(data) for topic, _, data in read_view(d / "live.mcap")}
    plotted = [s["value"] for pid, cfg in panels.items() if pid.startswith("Plot") for s in cfg["paths"]]
    assert len(plotted) == 24
    for value in plotted:
        topic, path = value.split(".", 1)
        assert isinstance(_resolve(last[topic], path), float), value
