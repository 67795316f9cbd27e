"""``robot-agent --backend arcos`` and ``amigobot-sim`` as real processes on loopback.

- The agent against an ARCOS robot served by the test itself (an :class:`ArcosServerCore` behind
  a TCP socket on a thread, recording every packet it receives with its arrival time), with the
  test as the controller on Zenoh: its own command watchdog (VEL 0 within watchdog_s + 0.5 s of
  a silent controller), SIGTERM (VEL 0, RVEL 0, then CLOSE), a lost link (exit 3, one line).
- 10,000 damaged packets on ``amigobot-sim``'s port: no crash, every bad packet counted, no motion.
- The Section VI lab through the whole chain: ``fleet-controller`` -> three ``robot-agent
  --backend arcos`` -> three ``amigobot-sim``, every bound held.
- Usage errors of the new flags, in process.
"""

from __future__ import annotations

import json
import random
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
import yaml
from conftest import REPO, _env, free_port, lab_raw, unique_fleet_id, wait_until
from test_agent_process import Controller
from test_arcos_codec import _damaged
from test_arcos_sim import ENABLE_1, OPEN_PACKET, RawClient, connect, sips_of

from emulator import arcos
from emulator.arcos import ArcosParams, PacketParser
from emulator.arcos_server import ArcosServerCore
from emulator.firmware import FirmwareParams
from fleet.log.recorder import read_messages
from fleet.net import wire
from robot_agent import cli as agent_cli

ROBOT = 2
STARTUP_S = 20.0
WATCHDOG_S = 2.0  # robot_model.watchdog_s of the lab configuration (the agent's watchdog)


def arcos_config(directory: Path, fleet_id: str, links: dict[int, str], name: str = "arcos.yaml", **top) -> Path:
    """The lab configuration, no network block, with ``arcos:`` links on the given robots."""
    raw = lab_raw()
    raw.pop("network", None)
    raw["fleet_id"] = fleet_id
    for entry in raw["robots"]:
        if entry["id"] in links:
            entry["arcos"] = links[entry["id"]]
    raw.update(top)
    path = directory / name
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


class TestRobot:
    """An emulated AmigoBot on a loopback TCP port, served from a thread of the test process."""

    __test__ = False

    def __init__(self, pose=(0.0, 0.0, 0.0)) -> None:
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.core = ArcosServerCore(FirmwareParams(), ArcosParams(), pose, time.monotonic())
        self.parser = PacketParser()
        self.received: list[tuple[float, arcos.Packet]] = []  # (time.monotonic() on arrival, packet)
        self.lock = threading.Lock()
        self.client: socket.socket | None = None
        self._stop = threading.Event()
        self._drop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    @property
    def spec(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    def packets(self, since: float = 0.0) -> list[tuple[float, arcos.Packet]]:
        with self.lock:
            return [(t, p) for t, p in self.received if t >= since]

    def drop_client(self) -> None:
        """Close the client's connection, as a robot that went away."""
        self._drop.set()

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5.0)
        self.listener.close()

    def _serve(self) -> None:
        core = self.core
        while not self._stop.is_set():
            with self.lock:
                out = core.advance(time.monotonic())
            if self.client is not None and out:
                self._send(out)
            if self.client is not None and self._drop.is_set():
                self.client.close()
                self.client = None
                with self.lock:
                    core.disconnect(time.monotonic())
                continue
            watched = self.client or self.listener
            timeout = min(max(core.next_event_time() - time.monotonic(), 0.0), 0.02)
            ready, _, _ = select.select([watched], [], [], timeout)
            if not ready:
                continue
            if self.client is None:
                self.client, _ = self.listener.accept()
                continue
            try:
                data = self.client.recv(4096)
            except OSError:
                data = b""
            now = time.monotonic()
            with self.lock:
                if not data:
                    core.disconnect(now)
                    self.client.close()
                    self.client = None
                    continue
                self.received += [(now, p) for p in self.parser.feed(data)]
                reply = core.feed(now, data)
            if reply:
                self._send(reply)
        if self.client is not None:
            self.client.close()

    def _send(self, data: bytes) -> None:
        try:
            self.client.sendall(data)
        except OSError:  # the agent went away: its end of the stream comes with the next read
            pass


@pytest.fixture
def robot():
    r = TestRobot()
    yield r
    r.close()


@pytest.fixture
def controller():
    ctl = Controller(unique_fleet_id("arcos"), ROBOT)
    yield ctl
    ctl.close()


def last_state(ctl: Controller) -> dict | None:
    """The newest state the controller received (after taking in what arrived)."""
    ctl.poll()
    return ctl.received[-1][1] if ctl.received else None


def motion(packets) -> list[tuple[float, int, int | None]]:
    return [(t, p.ptype, arcos.int_arg(p)) for t, p in packets if p.ptype in (arcos.VEL, arcos.RVEL, arcos.E_STOP)]


# ------------------------------------------------------------------ the agent's watchdog, SIGTERM


@pytest.mark.process
def test_silent_controller_gets_vel_0_and_sigterm_stops_and_closes(tmp_path, robot, controller, spawn_agent):
    ctl = controller
    config = arcos_config(tmp_path, ctl.fleet_id, {ROBOT: robot.spec})
    agent = spawn_agent(config, ROBOT, connect=[ctl.endpoint], extra_args=["--verbose"])  # backend from arcos:
    assert ctl.wait_alive(STARTUP_S), agent.stderr()
    assert wait_until(lambda: last_state(ctl) is not None, 5.0), agent.stderr()
    assert not last_state(ctl)["stopped"]
    assert robot.core.motors_enabled

    # the controller drives for 1 s at 10 Hz, then falls silent
    sends = []
    for _ in range(10):
        ctl.send(0.2, 0.1)
        sends.append(time.monotonic())
        time.sleep(0.1)
    t_last = sends[-1]
    assert wait_until(lambda: any(a == 0 for _, c, a in motion(robot.packets(t_last))), WATCHDOG_S + 1.5)
    moves = motion(robot.packets(sends[0] - 0.01))
    # positive case, same clock and loop: every command reached the robot as VEL 200 / RVEL 6 at once
    driven = [(t, c, a) for t, c, a in moves if a != 0]
    assert [a for _, c, a in driven if c == arcos.VEL] == [200] * 10
    assert [a for _, c, a in driven if c == arcos.RVEL] == [6] * 10
    # silence: VEL 0 and RVEL 0, at the watchdog time, within watchdog_s + 0.5 s
    zeros = [(t, c) for t, c, a in moves if a == 0]
    assert [c for _, c in zeros[:2]] == [arcos.VEL, arcos.RVEL]
    assert WATCHDOG_S - 0.05 <= zeros[0][0] - t_last <= WATCHDOG_S + 0.5, zeros[0][0] - t_last
    print(f"VEL 0 reached the robot {zeros[0][0] - t_last:.3f} s after the last command (watchdog_s {WATCHDOG_S})")
    assert robot.core.counters["watchdog_stops"] == 0  # PULSE kept the robot's own watchdog fed
    assert wait_until(lambda: last_state(ctl)["stopped"], 2.0)
    assert last_state(ctl)["cmd_seq"] == 9

    # drive again, then SIGTERM while the robot moves
    t_drive = time.monotonic()
    for _ in range(5):
        ctl.send(0.25, 0.0)
        time.sleep(0.1)
    assert wait_until(lambda: [a for _, c, a in motion(robot.packets(t_drive)) if c == arcos.RVEL] == [0] * 5, 2.0)
    assert robot.core.target_v == 0.25
    t_term = time.monotonic()
    assert agent.terminate(timeout=10.0) == 0, agent.stderr()
    tail = [p for _, p in robot.packets(t_term)]
    kinds = [p.ptype for p in tail if p.ptype != arcos.PULSE]
    assert kinds[:3] == [arcos.VEL, arcos.RVEL, arcos.CLOSE], kinds
    assert [arcos.int_arg(p) for p in tail if p.ptype in (arcos.VEL, arcos.RVEL)][:2] == [0, 0]
    assert robot.core.phase == "wait_sync0" and not robot.core.motors_enabled
    assert last_state(ctl)["stopped"]  # the last state on the wire says stopped
    err = agent.stderr()
    assert "robot 2 stopped (SIGTERM)" in err and "Traceback" not in err


@pytest.mark.process
def test_lost_robot_link_is_exit_3_with_one_line(tmp_path, robot, controller, spawn_agent):
    ctl = controller
    config = arcos_config(tmp_path, ctl.fleet_id, {ROBOT: robot.spec})
    agent = spawn_agent(config, ROBOT, connect=[ctl.endpoint])
    assert ctl.wait_alive(STARTUP_S), agent.stderr()
    ctl.send(0.1, 0.0)
    assert wait_until(lambda: robot.core.target_v == 0.1, 3.0)
    robot.drop_client()
    assert agent.popen.wait(10.0) == 3
    lines = agent.stderr().strip().splitlines()
    assert lines == [f"robot-agent: error: lost the robot link {robot.spec}: the robot closed the connection"]


# ------------------------------------------------------------------ junk on amigobot-sim's port


@pytest.mark.process
def test_10000_damaged_packets_on_the_simulator_port(tmp_path):
    config = arcos_config(tmp_path, unique_fleet_id("junk"), {})
    port = free_port()
    err_path = tmp_path / "sim.stderr"
    with open(err_path, "wb") as err:
        proc = subprocess.Popen([sys.executable, "-m", "robot_agent.arcos_sim", "--config", str(config), "--id",
                                 str(ROBOT), "--port", str(port), "--verbose"], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=err, env=_env(), cwd=REPO)
    try:
        client = RawClient(connect(port, proc))
        client.handshake()
        client.send(OPEN_PACKET + ENABLE_1)
        before = sips_of(client.packets_until(time.monotonic() + 0.3))
        assert before and before[-1][1].motors_enabled
        rng = random.Random(11)  # the stream of test_arcos_codec.test_server_fed_only_junk_never_moves
        n_bad = 0
        for _ in range(100):
            chunk = bytearray()
            for _ in range(100):
                kind = rng.choice(["flipped", "bad_length", "truncated", "garbage"])
                n_bad += kind != "garbage"
                chunk += _damaged(rng, kind)
            client.send(bytes(chunk))
            client.packets_until(time.monotonic() + 0.005)
        after = sips_of(client.packets_until(time.monotonic() + 0.5))
        assert after and proc.poll() is None  # still serving SIPs
        x0, y0, th0 = before[-1][1].xpos, before[-1][1].ypos, before[-1][1].thpos
        for _, s in after:
            assert (s.xpos, s.ypos, s.thpos, s.left_vel, s.right_vel) == (x0, y0, th0, 0, 0)
        client.sock.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    line = err_path.read_text().strip().splitlines()[-1]
    c = json.loads(line[line.index("counters ") + len("counters "):])
    assert c["vel_commands"] == c["rvel_commands"] == c["estops"] == 0
    reformed = c["valid_packets"] - 5  # SYNC0, SYNC1, SYNC2, OPEN, ENABLE
    assert reformed == c["unknown_commands"]  # cut-off ends that happened to form a packet: ignored
    assert c["bad_checksum"] + c["bad_length"] + c["truncated"] + reformed >= n_bad >= 7_000
    assert c["garbage_bytes"] > 0
    print(f"{n_bad} damaged packets (+ garbage): bad_checksum {c['bad_checksum']}, bad_length {c['bad_length']}, "
          f"truncated {c['truncated']}, reformed {reformed}, garbage_bytes {c['garbage_bytes']}")


# ------------------------------------------------------------------ the Section VI lab, whole chain


@pytest.mark.process
def test_section_vi_lab_through_three_arcos_agents_and_simulators(tmp_path):
    """fleet-controller -> 3 robot-agent --backend arcos -> 3 amigobot-sim on loopback, 5 s of
    the lab run (its transient, where the worst margin is): exit 0, no bound crossed, states at
    the SIP rate, every robot stopped and closed."""
    raw = yaml.safe_load((REPO / "configs" / "lab-amigobots.yaml").read_text())
    raw["fleet_id"] = unique_fleet_id("lab")
    ports = {entry["id"]: free_port() for entry in raw["robots"]}
    for entry in raw["robots"]:
        entry["arcos"] = f"tcp:127.0.0.1:{ports[entry['id']]}"
    config = tmp_path / "lab-amigobots.yaml"
    config.write_text(yaml.safe_dump(raw, sort_keys=False))
    sims = {}
    try:
        for rid, port in ports.items():
            with open(tmp_path / f"sim{rid}.stderr", "wb") as err:
                sims[rid] = subprocess.Popen(
                    [sys.executable, "-m", "robot_agent.arcos_sim", "--config", str(config), "--id", str(rid),
                     "--port", str(port), "--verbose"],
                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, env=_env(), cwd=REPO)
        for rid, port in ports.items():  # listening (a probe connection is a session of its own)
            connect(port, sims[rid]).close()
        log = tmp_path / "run.mcap"
        run = subprocess.run([sys.executable, "-m", "fleet.cli.controller", "--config", str(config), "--duration",
                              "5", "--log", str(log), "--json"], env=_env(), cwd=tmp_path, capture_output=True,
                             text=True, timeout=120, stdin=subprocess.DEVNULL, check=False)
        assert run.returncode == 0, run.stderr
        assert "Traceback" not in run.stderr
        summary = json.loads(run.stdout)
        for proc in sims.values():
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(10) == 0
    finally:
        for proc in sims.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
    assert summary["stopped_by"] == "completed" and summary["ticks"] == 50
    assert summary["violations"] == {"ppc": False, "collision": False, "connectivity": False, "angle": False}
    assert summary["worst_margin"] > 0
    assert summary["delivery_ratio"] == 1.0
    print(f"ARCOS chain, 5 s of Section VI: worst margin {summary['worst_margin']:+.4f}")
    for rid in ports:
        health = summary["loop_health"][str(rid)]
        assert health["stale_ticks"] == 0, health
        line = (tmp_path / f"sim{rid}.stderr").read_text().strip().splitlines()[-1]
        c = json.loads(line[line.index("counters ") + len("counters "):])
        assert c["opens"] == 1 and c["closes"] == 1, c  # one session, ended by the agent's CLOSE
        assert c["vel_commands"] >= 45 and c["bad_checksum"] == c["bad_length"] == 0, c
        assert c["sips_sent"] >= 50
    # the log holds each robot's states, one per SIP, the last one stopped
    contents = read_messages(log)
    for rid in ports:
        states = [msgpack.unpackb(m.data) for m in contents.topic(wire.state_key(raw["fleet_id"], rid))]
        assert len(states) >= 50 and states[-1]["stopped"]


# ------------------------------------------------------------------ usage errors, in process


@pytest.mark.parametrize("extra, links, field", [
    (["--ids", "1-3", "--backend", "arcos"], {}, "--ids"),
    (["--ids", "1-3"], {2: "tcp:127.0.0.1:8101"}, "--ids"),
    (["--id", "2", "--backend", "emulated", "--arcos", "tcp:127.0.0.1:8101"], {}, "--arcos"),
    (["--id", "2", "--emulate-network"], {}, "--emulate-network"),
    (["--id", "2", "--backend", "arcos"], {}, "--arcos"),
    (["--id", "2", "--arcos", "udp:127.0.0.1:8101"], {}, "--arcos"),
    (["--id", "7", "--backend", "arcos", "--arcos", "tcp:127.0.0.1:8101"], {}, "--id"),
])
def test_arcos_backend_usage_errors_exit_2_with_one_line(tmp_path, capsys, extra, links, field):
    config = arcos_config(tmp_path, "usage", links)
    assert agent_cli.main(["--config", str(config), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"robot-agent: error: {field}"), err


def test_arcos_backend_unreachable_robot_exit_3(tmp_path, capsys):
    port = free_port()
    config = arcos_config(tmp_path, "unreachable", {ROBOT: f"tcp:127.0.0.1:{port}"})
    # the link is opened before any Zenoh session: refused at once, exit 3
    assert agent_cli.main(["--config", str(config), "--id", str(ROBOT), "--connect", "tcp/127.0.0.1:1"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.match(rf"robot-agent: error: cannot connect to tcp:127\.0\.0\.1:{port}", err[0]), err
