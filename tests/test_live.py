"""fleet-controller --live: the Foxglove WebSocket live view (fleet.run.live), the flags, and what
the terminal shows at the end of a run (fleet.cli.report).

The process tests start a real 3-robot fleet-controller (which spawns its robot-agents) on
loopback with a fresh fleet id, and talk to its Foxglove server with a plain ``websockets``
client speaking the SDK's subprotocol (``foxglove.sdk.v1``): advertise, subscribe, binary
message data (opcode 1: uint32 subscription id, uint64 log time, payload; little-endian).
"""

from __future__ import annotations

import asyncio
import fcntl
import io
import json
import math
import os
import pty
import re
import socket
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest
import websockets
from conftest import REPO, _env, free_port, unique_fleet_id, wait_until, write_config
from rich.console import Console
from test_foxglove_view import check

from fleet.cli import controller as controller_cli
from fleet.config import load_config
from fleet.errors import ConfigError
from fleet.log import foxglove as fx
from fleet.log.layout import DIAGNOSTICS_TOPIC, summary_path_for
from fleet.log.recorder import read_messages
from fleet.run.live import LiveOptions, LiveView, parse_live
from fleet.run.realtime import RunResult
from fleet.run.virtual import run_virtual

#: The subprotocol the SDK's server accepts (rust/foxglove/src/websocket/handshake.rs).
SUBPROTOCOL = "foxglove.sdk.v1"
PERFECT = {"downlink": {"delay_ms": 0, "jitter_ms": 0, "loss": 0.0},
           "uplink": {"delay_ms": 0, "jitter_ms": 0, "loss": 0.0}, "seed": 1}
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def controller_cmd(config: Path, log: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "fleet.cli.controller", "--config", str(config), "--log", str(log), *args]


# --------------------------------------------------------------------------- a Foxglove client


class Watched:
    """What the client saw: server info, advertised channels by id, decoded messages by topic."""

    def __init__(self) -> None:
        self.server_info: dict = {}
        self.subprotocol: str | None = None
        self.channels: dict[int, dict] = {}
        self.messages: dict[str, list[tuple[int, dict]]] = {}


async def watch(port: int, proc: subprocess.Popen, timeout: float) -> Watched:
    """Connect as soon as the server listens, subscribe to every channel advertised, decode every
    message until the server goes away (the run's end)."""
    seen = Watched()
    deadline = time.monotonic() + timeout
    while True:  # the server starts before the agents: poll until it accepts
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=2,
                                          max_size=None)
            break
        except (TimeoutError, OSError, websockets.exceptions.InvalidHandshake):
            assert proc.poll() is None, "the controller exited before its live server accepted a client"
            assert time.monotonic() < deadline, "the live server never accepted a connection"
            await asyncio.sleep(0.05)
    seen.subprotocol = ws.subprotocol
    subs: dict[int, dict] = {}
    try:
        while time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(ws.recv(), deadline - time.monotonic())
            except (TimeoutError, websockets.exceptions.ConnectionClosed):
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "serverInfo":
                    seen.server_info = op
                elif op["op"] == "advertise":
                    new = []
                    for ch in op["channels"]:
                        seen.channels[ch["id"]] = ch
                        sid = len(subs) + 1
                        subs[sid] = ch
                        new.append({"id": sid, "channelId": ch["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if frame[0] != 1:  # only message data is expected
                continue
            sid, log_time = struct.unpack_from("<IQ", frame, 1)
            ch = subs[sid]
            assert ch["encoding"] == "json"
            seen.messages.setdefault(ch["topic"], []).append((log_time, json.loads(frame[13:])))
    finally:
        await ws.close()
    return seen


@pytest.mark.process
def test_live_view_over_websocket(tmp_path):
    """A real 3-robot run with --live: a Foxglove-protocol client subscribes to every advertised
    channel and decodes scene, error, link and log messages while the run goes; each matches
    its advertised schema, and a scene's robot pose is the one the log's diagnostics hold for
    that tick. Stdout, a file here, still gets the summary JSON."""
    config = write_config(tmp_path, network=PERFECT, fleet_id=unique_fleet_id("live"), duration_s=4.0)
    log = tmp_path / "run.mcap"
    port = free_port()
    with open(tmp_path / "stdout", "wb") as out, open(tmp_path / "stderr", "wb") as err:
        proc = subprocess.Popen(controller_cmd(config, log, "--live", f"127.0.0.1:{port}"), stdin=subprocess.DEVNULL,
                                stdout=out, stderr=err, env=_env(), cwd=tmp_path)
    try:
        seen = asyncio.run(watch(port, proc, timeout=60))
        assert proc.wait(30) == 0, (tmp_path / "stderr").read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    stderr = (tmp_path / "stderr").read_text()
    assert f"live view on ws://127.0.0.1:{port}" in stderr
    summary = json.loads((tmp_path / "stdout").read_text())  # not a terminal: the JSON
    assert summary["ticks"] == 40

    assert seen.subprotocol == SUBPROTOCOL and seen.server_info["name"] == "fleet-controller"
    advertised = {ch["topic"]: ch for ch in seen.channels.values()}
    assert set(advertised) == set(dict(fx.VIEW_CHANNELS))
    for topic, ch in advertised.items():
        assert ch["schemaEncoding"] == "jsonschema" and json.loads(ch["schema"]) == dict(fx.VIEW_CHANNELS)[topic]
    counts = {topic: len(msgs) for topic, msgs in seen.messages.items()}
    print(f"\nlive messages received: {counts}")
    for topic in fx.TICK_TOPICS:  # subscribed within the start-up: every tick, or nearly
        assert 30 <= counts.get(topic, 0) <= 40, counts
    for topic, msgs in seen.messages.items():
        for _, msg in msgs:
            check(json.loads(advertised[topic]["schema"]), msg)
    names = [m["name"] for _, m in seen.messages[fx.LOG_TOPIC]]
    assert "stop" in names, names

    diags = {round(d["t"] * 1e9): d for d in (m.decode() for m in read_messages(log).topic(DIAGNOSTICS_TOPIC))}
    log_time, scene = seen.messages[fx.SCENE_TOPIC][-5]
    diag = diags[log_time]  # the scene's time is its tick's
    robot1 = next(e for e in scene["entities"] if e["id"] == "robot/1")
    arrow = robot1["arrows"][-1]  # reported (the faint one at the ground truth comes first)
    p, q = arrow["pose"]["position"], arrow["pose"]["orientation"]
    pose = (p["x"], p["y"], 2 * math.atan2(q["z"], q["w"]))
    print(f"robot 1 at tick {diag['tick']}: x {pose[0]:.4f} m, y {pose[1]:.4f} m, theta {pose[2]:.4f} rad "
          f"(diagnostics {diag['poses'][0]})")
    assert pose[:2] == tuple(diag["poses"][0][:2])
    assert math.isclose(pose[2], diag["poses"][0][2], abs_tol=1e-12)
    edges = dict(seen.messages[fx.EDGE_ERRORS_TOPIC])[log_time]["edges"]
    assert [e["error"] for e in edges] == diag["distance_errors"]


@pytest.mark.process
def test_live_port_taken_exits_3_before_anything_moves(tmp_path):
    config = write_config(tmp_path, network=PERFECT, fleet_id=unique_fleet_id("busy"), duration_s=1.0)
    log = tmp_path / "run.mcap"
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.run(controller_cmd(config, log, "--live", str(port)), capture_output=True, text=True,
                              env=_env(), cwd=tmp_path, timeout=60)
    assert proc.returncode == 3, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"fleet-controller: error: --live 127.0.0.1:{port}: "), lines
    assert "in use" in lines[0]
    assert not log.exists() and proc.stdout == ""  # no log, no agent, no summary


@pytest.mark.process
def test_stalled_viewer_does_not_hold_up_the_publisher():
    """A viewer that subscribes and then reads nothing: the publisher still drains every tick
    (the SDK drops the viewer's oldest messages), drops nothing, and close() returns."""
    config = load_config(REPO / "configs" / "lab.yaml")
    records = []
    run_virtual(config, duration_s=5.0, on_tick=records.append)
    live = LiveView(fx.FleetView.from_config(config), LiveOptions("127.0.0.1", 0), config.rate_hz).start()
    try:
        from websockets.sync.client import connect

        with connect(f"ws://127.0.0.1:{live.port}", subprotocols=[SUBPROTOCOL], close_timeout=0.5) as ws:
            json.loads(ws.recv())  # serverInfo
            adv = json.loads(ws.recv())
            subs = [{"id": k, "channelId": ch["id"]} for k, ch in enumerate(adv["channels"])]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            assert wait_until(lambda: live._channels[fx.SCENE_TOPIC].has_sinks(), 5)
            for _ in range(20):  # 1000 ticks, about 6 MB of scenes, never read by the viewer
                for rec in records:
                    live.tick(rec)
            # the queue empties as the last item is taken, before it is published: wait for both
            assert wait_until(lambda: not live._items and live.published >= 4 * 1000, 60), \
                (len(live._items), live.published)
            assert live.dropped == 0 and live.errors == 0, live.last_error
            live.close()  # returns although the viewer never reads (the server's stop is left to time out)
            assert live._thread is None and live._server is None
    finally:
        live.close()


# --------------------------------------------------------------------------- the sink, no server


class _Record:
    def __init__(self, t: float) -> None:
        self.t, self.lateness_s = t, 0.0


def test_sink_only_queues_decimates_and_drops_when_full(monkeypatch):
    monkeypatch.setattr("fleet.run.live.MAX_QUEUE", 10)
    view = fx.FleetView("lab", [1, 2, 3], [[1, 2], [1, 3], [2, 3]], [[0, 0], [1, 0], [0.5, 0.8]])
    live = LiveView(view, LiveOptions(rate_hz=2.0), tick_rate_hz=10.0)  # never started: no server, no thread
    assert live.every == 5
    for k in range(10):
        live.tick(_Record(k * 0.1))
    assert [r.t for r in live._items] == [0.0, 0.5]  # every 5th tick
    live.event(1.0, "start", law="x")
    for _ in range(20):
        live.commands(0.0, [(1, b"\x80", 0.0, None)])
    assert len(live._items) == 10 and live.dropped == 13
    assert live._next_tick == pytest.approx(1.0)
    live.close()  # nothing started: nothing to stop


@pytest.mark.parametrize("text, host, port", [("8765", "127.0.0.1", 8765), ("0.0.0.0:9000", "0.0.0.0", 9000),
                                              ("localhost:0", "localhost", 0), ("[::1]:8765", "::1", 8765)])
def test_parse_live(text, host, port):
    assert parse_live(text) == (host, port)


@pytest.mark.parametrize("args, field", [
    (["--live", "nope"], "--live"), (["--live", "1.2.3.4:99999"], "--live"), (["--live", "a b:1"], "--live"),
    (["--live-rate", "2"], "--live-rate"), (["--live", "--live-rate", "20"], "--live-rate"),
    (["--live-rate", "-1"], "--live-rate"),
])
def test_bad_live_flags_exit_2_with_one_line(tmp_path, capsys, args, field):
    config = write_config(tmp_path, network=PERFECT)
    assert controller_cli.main(["--config", str(config), *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("fleet-controller: error: ") and field in err, err
    with pytest.raises(ConfigError, match="--live"):
        parse_live("host:port")


# --------------------------------------------------------------------------- the end of a run


@pytest.fixture(scope="module")
def lab_summary() -> dict:
    config = load_config(REPO / "configs" / "lab.yaml")
    return run_virtual(config, duration_s=3.0).summary("realtime")


def test_report_has_edges_robots_verdict_and_where_to_look(lab_summary):
    console = Console(file=io.StringIO(), width=160, color_system=None)
    from fleet.cli.report import print_report

    print_report(lab_summary, console=console, log_path="logs/lab.mcap", summary_path="logs/lab.summary.json",
                 config_path="configs/lab.yaml")
    text = console.file.getvalue()
    rows = {line.split()[0]: line.split() for line in text.splitlines() if line.strip()}
    for k, edge in enumerate(("1-2", "1-3", "2-3")):
        assert rows[edge][1] == f"{lab_summary['worst_edge_margin'][k]:+.3f}"
        assert rows[edge][2] == f"{lab_summary['final_error'][k]:+.4f}"
    for rid in ("1", "2", "3"):
        assert rows[rid][1] == f"{lab_summary['link'][rid]['downlink_delivery_ratio']:.1%}"
    assert "inside every prescribed bound" in text
    assert "fleet-log plot logs/lab.mcap --out out/lab" in text
    assert "fleet-controller --config configs/lab.yaml --live" in text
    broken = {**lab_summary, "violations": {**lab_summary["violations"], "ppc": True}}
    console = Console(file=io.StringIO(), width=160, color_system=None)
    print_report(broken, console=console, log_path=None, summary_path=None, config_path=None)
    assert "VIOLATED: ppc" in console.file.getvalue()


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("tty, flags, json_out", [(False, [], True), (True, [], False), (True, ["--json"], True)])
def test_stdout_gets_json_unless_a_terminal(tmp_path, monkeypatch, lab_summary, tty, flags, json_out):
    """The choice alone (the run replaced): JSON on a pipe or with --json, the report on a terminal."""
    class Run:
        def __init__(self, *args, **kwargs) -> None:
            pass

        def run(self) -> RunResult:
            return RunResult(0, "completed", summary=lab_summary, log_path=tmp_path / "x.mcap",
                             summary_path=tmp_path / "x.summary.json")

    monkeypatch.setattr(controller_cli, "RealtimeRun", Run)
    out = _Tty() if tty else io.StringIO()
    monkeypatch.setattr(sys, "stdout", out)
    config = write_config(tmp_path, network=PERFECT)
    assert controller_cli.main(["--config", str(config), "--quiet", *flags]) == 0
    text = out.getvalue()
    if json_out:
        assert json.loads(text) == lab_summary
    else:
        assert "verdict" in text and "Edges" in text and '"max_error"' not in text


@pytest.mark.process
def test_terminal_report_under_a_pseudo_terminal(tmp_path):
    """The real controller with stdout on a pseudo-terminal prints the human report (not the
    JSON); the JSON is beside the log."""
    config = write_config(tmp_path, network=PERFECT, fleet_id=unique_fleet_id("tty"), duration_s=1.0)
    log = tmp_path / "run.mcap"
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 220, 0, 0))
    with open(tmp_path / "stderr", "wb") as err:
        proc = subprocess.Popen(controller_cmd(config, log, "--quiet"), stdin=subprocess.DEVNULL, stdout=slave,
                                stderr=err, env=_env(), cwd=tmp_path)
    os.close(slave)
    chunks = []
    try:
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: the child closed the terminal
                break
            if not data:
                break
            chunks.append(data)
        assert proc.wait(60) == 0, (tmp_path / "stderr").read_text()
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
    text = ANSI.sub("", b"".join(chunks).decode(errors="replace"))
    assert '"max_error"' not in text and not text.lstrip().startswith("{")
    for needle in ("Edges", "Robots", "1-2", "1-3", "2-3", "verdict", str(log), "fleet-log plot", "--live"):
        assert needle in text, (needle, text)
    summary = json.loads(summary_path_for(log).read_text())
    assert summary["ticks"] == 10
    assert f"{summary['worst_edge_margin'][0]:+.3f}" in text
