"""fleet-controller end to end: real processes, real Zenoh on loopback (multicast off).

Each process test starts ``python -m fleet.cli.controller`` (which spawns its robot-agents) in a
temporary directory, with a fresh fleet id, and reads the MCAP log it leaves. The few pure
pieces of ``fleet.run.realtime`` (schedule, paths) are tested in-process at the end.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
from conftest import (
    REPO,
    agent_children,
    endpoint,
    free_port,
    lab_raw,
    unique_fleet_id,
    wait_until,
    write_config,
)
from mcap.reader import make_reader

from fleet.cli.controller import main
from fleet.config import DEFAULT_NICE, load_config
from fleet.log.layout import DIAGNOSTICS_TOPIC, EVENTS_TOPIC, SUMMARY_ATTACHMENT, resolve_log_path, summary_path_for
from fleet.log.reader import summary_from_log
from fleet.log.recorder import read_messages
from fleet.net import wire
from fleet.run.protocol import STOP_ROUNDS, TickSchedule
from fleet.run.realtime import agent_endpoint, set_niceness

RATE = 10.0
UP_TIMEOUT_S = 20.0  # cold interpreters import numpy, scipy and zenoh
PERFECT = {"downlink": {"delay_ms": 0, "jitter_ms": 0, "loss": 0.0},
           "uplink": {"delay_ms": 0, "jitter_ms": 0, "loss": 0.0}, "seed": 1}


# --------------------------------------------------------------------------- helpers


class Controller:
    """A ``fleet-controller`` subprocess with stdout/stderr in files (agents inherit stderr)."""

    def __init__(self, tmp_path: Path, config: Path, *args: str, log: Path | None = None) -> None:
        self.log = log or tmp_path / "run.mcap"
        self.out_path = tmp_path / "controller.stdout"
        self.err_path = tmp_path / "controller.stderr"
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
        env["PYTHONUNBUFFERED"] = "1"
        cmd = [sys.executable, "-m", "fleet.cli.controller", "--config", str(config),
               "--log", str(self.log), *args]
        with open(self.out_path, "wb") as out, open(self.err_path, "wb") as err:
            self.popen = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err,
                                          env=env, cwd=tmp_path)
        self.agent_pids: dict[int, int] = {}

    @property
    def pid(self) -> int:
        return self.popen.pid

    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def wait_running(self, timeout: float = UP_TIMEOUT_S) -> None:
        """Until the controller says every robot is up; remembers the agents' pids."""
        ok = wait_until(lambda: "all robots up" in self.stderr() or self.popen.poll() is not None, timeout)
        assert ok and self.popen.poll() is None, f"controller not running:\n{self.stderr()}"
        self.agent_pids = agents_of(self.pid)

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            raise AssertionError(f"controller did not exit in {timeout} s:\n{self.stderr()}") from None

    def summary(self) -> dict:
        return json.loads(self.stdout())

    def cleanup(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait(5)
        for pid in self.agent_pids.values():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def agents_of(parent: int) -> dict[int, int]:
    """robot id -> pid of the one-robot robot-agent children of ``parent`` (from /proc)."""
    return {int(argv[argv.index("--id") + 1]): pid for pid, argv in agent_children(parent).items() if "--id" in argv}


def gone(pid: int) -> bool:
    """The process has exited (no longer exists, or a zombie nobody reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(") ", 1)[1].startswith("Z")
    except FileNotFoundError:
        return True


@pytest.fixture
def controller(tmp_path):
    started: list[Controller] = []

    def start(config: Path, *args: str, **kwargs) -> Controller:
        ctl = Controller(tmp_path, config, *args, **kwargs)
        started.append(ctl)
        return ctl

    yield start
    for ctl in started:
        ctl.cleanup()


def events(contents) -> list[dict]:
    return [m.decode() for m in contents.topic(EVENTS_TOPIC)]


def event(contents, name: str) -> dict:
    found = [e for e in events(contents) if e["event"] == name]
    assert found, f"no {name!r} event in {[e['event'] for e in events(contents)]}"
    return found[0]


def commands(contents, fleet: str, rid: int) -> list[tuple[float, dict]]:
    """(log time, command map) of every command recorded for robot ``rid``."""
    return [(m.log_time_s, msgpack.unpackb(m.data)) for m in contents.topic(wire.cmd_key(fleet, rid))]


def link_events(contents, fleet: str, rid: int) -> list[dict]:
    return [ev for m in contents.topic(wire.link_key(fleet, rid)) for ev in msgpack.unpackb(m.data)["events"]]


def assert_finished_mcap(path: Path) -> None:
    """The mcap library reads the file through its summary section and index."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        assert summary.chunk_indexes
        assert sum(1 for _ in reader.iter_messages()) == summary.statistics.message_count


# --------------------------------------------------------------------------- runs to the end


@pytest.mark.process
def test_lab_run_perfect_link(tmp_path, controller):
    """3 s lab run: exit 0, a finished MCAP with ~30 commands and ~30 states per robot, the
    summary on stdout = summary.json = attachment = recomputed from the log, no violation."""
    fleet = unique_fleet_id()
    config_path = write_config(tmp_path, network=PERFECT, fleet_id=fleet, duration_s=3.0)
    config = load_config(config_path)
    ctl = controller(config_path, "--quiet")
    assert ctl.wait(40) == 0, ctl.stderr()
    assert "Traceback" not in ctl.stderr() and ctl.stderr() == "", ctl.stderr()

    assert_finished_mcap(ctl.log)
    log = read_messages(ctl.log)
    assert not log.truncated
    assert log.metadata["fleet"]["mode"] == "realtime"
    # runtime.nice (default -5) where the controller may lower its niceness, else the inherited one
    inherited = os.getpriority(os.PRIO_PROCESS, 0)
    assert log.metadata["fleet"]["nice"] == str(DEFAULT_NICE if os.geteuid() == 0 else inherited)  # a string map
    start, stop = event(log, "start"), event(log, "stop")
    t0, t_end = start["t0"], stop["t_end"]
    assert stop["reason"] == "completed" and t_end - t0 == pytest.approx(3.0, abs=1e-6)
    rm = config.robot_model
    for rid in config.robot_ids:
        cmds = commands(log, fleet, rid)
        assert abs(len(cmds) - RATE * 3.0) <= 2, len(cmds)
        assert [c["seq"] for _, c in cmds] == list(range(1, len(cmds) + 1))
        assert all(math.isfinite(c["v"]) and math.isfinite(c["w"]) for _, c in cmds)
        assert all(abs(c["v"]) <= rm.v_max + 1e-12 and abs(c["w"]) <= rm.w_max + 1e-12 for _, c in cmds)
        assert all(c["v"] == 0.0 and c["w"] == 0.0 for _, c in cmds[-STOP_ROUNDS:])
        assert any(c["v"] != 0.0 for _, c in cmds[:-STOP_ROUNDS])
        # command stamps on the tick grid, recorded when published
        stamps = [c["stamp"] for _, c in cmds[:-STOP_ROUNDS]]
        assert [round((s - t0) * RATE) for s in stamps] == list(range(len(stamps)))
        assert all(0.0 <= t - c["stamp"] < 0.05 for t, c in cmds)
        # states at the firmware's 10 Hz report cycle
        states = [msgpack.unpackb(m.data) for m in log.topic(wire.state_key(fleet, rid))]
        in_run = [s["stamp"] for s in states if t0 <= s["stamp"] <= t_end]
        assert abs(len(in_run) - 30) <= 2, len(in_run)
        gaps = [b - a for a, b in zip(in_run, in_run[1:])]
        assert gaps and max(abs(g - 0.1) for g in gaps) < 0.01, gaps
        assert states[-1]["stopped"]  # the agent stopped its robot at the end
        assert len(log.topic(wire.truth_key(fleet, rid))) >= 30
    diags = [m.decode() for m in log.topic(DIAGNOSTICS_TOPIC)]
    assert [d["tick"] for d in diags] == list(range(30))
    assert all(not any(d["edge_breach"]) and not any(d["angle_breach"]) for d in diags)
    assert not [e for e in events(log) if e["event"] in ("barrier_breach", "fault", "agent_lost")]

    summary = ctl.summary()
    assert summary["mode"] == "realtime" and summary["name"] == config.name
    assert summary["violations"] == {"ppc": False, "collision": False, "connectivity": False, "angle": False}
    assert summary["ticks"] == 30 and summary["missed_ticks"] == 0
    assert summary["duration_s"] == pytest.approx(3.0, abs=0.15)
    assert summary["delivery_ratio"] == 1.0
    assert json.loads(summary_path_for(ctl.log).read_text()) == summary
    assert json.loads(log.attachments[SUMMARY_ATTACHMENT][1]) == summary
    assert json.loads(json.dumps(summary_from_log(ctl.log))) == summary  # fleet-log can redo it
    assert all(gone(pid) for pid in event(log, "agents_spawned")["pids"].values())


@pytest.mark.process
def test_compensated_lab_run_in_real_time(tmp_path, controller):
    """4 s lab run with the latency compensation over a 50 ms link each way: the real-time loop
    predicts every robot ahead of each tick and replays at the tick only those whose state came
    after; every tick runs, no bound breaks, every robot is propagated from its report and its
    downlink estimate is the link's delay (plus the loopback's)."""
    link = {"delay_ms": 50, "jitter_ms": 0, "loss": 0.0}
    config_path = write_config(tmp_path, network={"downlink": dict(link), "uplink": dict(link), "seed": 1},
                               fleet_id=unique_fleet_id(), duration_s=4.0,
                               controller={**lab_raw()["controller"], "latency_compensation": {"enabled": True}})
    ctl = controller(config_path, "--quiet")
    assert ctl.wait(40) == 0, ctl.stderr()
    log = read_messages(ctl.log)
    diags = [m.decode() for m in log.topic(DIAGNOSTICS_TOPIC)]
    assert [d["tick"] for d in diags] == list(range(40))
    assert all(not any(d["edge_breach"]) and not any(d["angle_breach"]) for d in diags)
    late = [d for d in diags if d["t_run"] >= 2.0]
    assert all(all(h > 0.05 for h in d["horizon_s"]) for d in late)  # report age + 50 ms ahead
    assert all(0.045 < est < 0.06 for est in late[-1]["downlink_est_s"]), late[-1]["downlink_est_s"]
    summary = ctl.summary()
    assert summary["missed_ticks"] == 0 and summary["delivery_ratio"] == 1.0
    assert not any(summary["violations"].values())


@pytest.mark.process
def test_downlink_loss_shows_in_log(tmp_path, controller):
    """30 % downlink loss: about 30 % of the recorded commands are 'dropped' link events."""
    fleet = unique_fleet_id()
    network = {**PERFECT, "downlink": {"delay_ms": 0, "jitter_ms": 0, "loss": 0.3}, "seed": 3}
    config_path = write_config(tmp_path, network=network, fleet_id=fleet, duration_s=3.0)
    ctl = controller(config_path, "--quiet")
    assert ctl.wait(40) == 0, ctl.stderr()
    log = read_messages(ctl.log)
    sent = dropped = delayed = 0
    for rid in (1, 2, 3):
        seqs = {c["seq"] for _, c in commands(log, fleet, rid)}
        evs = link_events(log, fleet, rid)
        lost = {e["seq"] for e in evs if e["event"] == "dropped"}
        passed = {e["seq"] for e in evs if e["event"] == "delayed"}
        assert not lost & passed and (lost | passed) <= seqs
        assert len(lost | passed) >= len(seqs) - 1  # every command reached the agent's link model
        sent += len(seqs)
        dropped += len(lost)
        delayed += len(passed)
    ratio = dropped / (dropped + delayed)
    # Binomial(~96, 0.3): sd 0.047
    assert 0.15 <= ratio <= 0.45, ratio
    summary = ctl.summary()
    assert summary["delivery_ratio"] == pytest.approx(1 - ratio)
    assert sum(r["link_events"].get("dropped", 0) for r in summary["link"].values()) == dropped


# --------------------------------------------------------------------------- interrupted runs


@pytest.mark.process
def test_sigint_finishes_log_and_leaves_no_agent(tmp_path, controller):
    fleet = unique_fleet_id()
    config_path = write_config(tmp_path, network=PERFECT, fleet_id=fleet, duration_s=60.0)
    ctl = controller(config_path)
    ctl.wait_running()
    assert set(ctl.agent_pids) == {1, 2, 3}
    time.sleep(1.0)
    ctl.popen.send_signal(signal.SIGINT)
    assert ctl.wait(10) == 0, ctl.stderr()
    assert "Traceback" not in ctl.stderr()
    assert wait_until(lambda: all(gone(p) for p in ctl.agent_pids.values()), 2.0)
    assert_finished_mcap(ctl.log)
    log = read_messages(ctl.log)
    stop = event(log, "stop")
    assert stop["reason"] == "SIGINT"
    summary = ctl.summary()
    assert summary["stopped_by"] == "SIGINT" and 0.5 < summary["duration_s"] < 3.0
    for rid in (1, 2, 3):
        cmds = commands(log, fleet, rid)
        assert all(c["v"] == 0.0 and c["w"] == 0.0 for _, c in cmds[-STOP_ROUNDS:])
        assert msgpack.unpackb(log.topic(wire.state_key(fleet, rid))[-1].data)["stopped"]


@pytest.mark.process
def test_agent_killed_stops_everything(tmp_path, controller):
    """Default policy 'stop': a SIGKILLed agent is noticed within 0.5 s; all robots stopped; exit 3."""
    fleet = unique_fleet_id()
    config_path = write_config(tmp_path, network=PERFECT, fleet_id=fleet, duration_s=60.0)
    ctl = controller(config_path)
    ctl.wait_running()
    time.sleep(0.5)
    os.kill(ctl.agent_pids[2], signal.SIGKILL)
    t_kill = time.time()
    assert ctl.wait(10) == 3, ctl.stderr()
    last = ctl.stderr().strip().splitlines()[-1]
    assert "robot 2" in last and "lost" in last, last
    assert wait_until(lambda: all(gone(p) for p in ctl.agent_pids.values()), 2.0)
    log = read_messages(ctl.log)
    assert not log.truncated
    lost = event(log, "agent_lost")
    assert lost["robot"] == 2 and 0.0 <= lost["t"] - t_kill < 0.5, lost["t"] - t_kill
    assert event(log, "stop")["reason"] == "agent_lost"
    assert len(log.topic(wire.estop_key(fleet))) == 1
    for rid in (1, 3):
        after = [c for t, c in commands(log, fleet, rid) if t >= lost["t"]]
        assert len(after) == STOP_ROUNDS and all(c["v"] == 0.0 and c["w"] == 0.0 for c in after)
        final = msgpack.unpackb(log.topic(wire.state_key(fleet, rid))[-1].data)
        assert final["stopped"] and final["v"] == 0.0


@pytest.mark.process
def test_agent_lost_continue_then_rejoins(tmp_path, controller, spawn_agent):
    """Policy 'continue': the others keep being driven, the lost robot's edges are flagged, and
    a new agent for it rejoins the run."""
    fleet = unique_fleet_id()
    port = free_port()
    config_path = write_config(tmp_path, network=PERFECT, fleet_id=fleet, duration_s=5.0,
                               runtime={"on_agent_loss": "continue", "on_breach": "continue"})  # a stuck
    # neighbour bends the formation past its heading bound: measured here, not stopped for
    ctl = controller(config_path, "--listen", endpoint(port))
    ctl.wait_running()
    time.sleep(0.5)
    os.kill(ctl.agent_pids[3], signal.SIGKILL)
    t_kill = time.time()
    time.sleep(1.0)
    spawn_agent(config_path, 3, connect=[endpoint(port)])
    assert ctl.wait(30) == 0, ctl.stderr()
    log = read_messages(ctl.log)
    lost, rejoined = event(log, "agent_lost"), event(log, "agent_rejoined")
    assert lost["robot"] == 3 and lost["t"] - t_kill < 0.5
    assert rejoined["robot"] == 3 and rejoined["t"] > lost["t"]
    assert event(log, "stop")["reason"] == "completed"
    diags = [m.decode() for m in log.topic(DIAGNOSTICS_TOPIC)]
    assert len(diags) == 50
    during = [d for d in diags if lost["t"] < d["t"] < rejoined["t"]]
    assert during and all(d["lost"] == [3] and d["stale_edges"] == [False, True, True] for d in during)
    after = [d for d in diags if d["t"] > rejoined["t"] + 0.5]
    assert after and all(d["lost"] == [] and d["state_ages"][2] < 0.3 for d in after)
    for rid in (1, 2):  # never stopped: driven at every tick
        cmds = [c for t, c in commands(log, fleet, rid)]
        assert len(cmds) == 50 + STOP_ROUNDS
        assert all(c["v"] != 0.0 or c["w"] != 0.0 for c in cmds[:-STOP_ROUNDS])
    assert ctl.summary()["events"]["agent_lost"] == 1


@pytest.mark.process
def test_controller_sigkill_leaves_readable_log_and_agents_exit(tmp_path, controller):
    fleet = unique_fleet_id()
    config_path = write_config(tmp_path, network=PERFECT, fleet_id=fleet, duration_s=60.0)
    ctl = controller(config_path, log=tmp_path / "killed.mcap")
    ctl.wait_running()
    time.sleep(2.0)  # > one flush interval (1 s) of running
    ctl.popen.kill()
    ctl.popen.wait(5)
    t_kill = time.monotonic()
    assert wait_until(lambda: all(gone(p) for p in ctl.agent_pids.values()), 4.0)
    assert time.monotonic() - t_kill < 4.0
    log = read_messages(ctl.log)
    assert log.truncated
    assert len(commands(log, fleet, 1)) >= 5
    partial = summary_from_log(log)
    assert partial["stopped_by"] is None and partial["ticks"] >= 5


@pytest.mark.process
def test_no_spawn_startup_timeout_names_missing_robot(tmp_path, controller, spawn_agent):
    """--no-spawn: agents started elsewhere connect to --listen; robot 3 never comes: exit 3 naming it."""
    fleet = unique_fleet_id()
    port = free_port()
    config_path = write_config(tmp_path, network=PERFECT, fleet_id=fleet, duration_s=3.0,
                               runtime={"startup_timeout_s": 4.0})
    ctl = controller(config_path, "--no-spawn", "--listen", endpoint(port))
    agents = [spawn_agent(config_path, rid, connect=[endpoint(port)]) for rid in (1, 2)]
    assert ctl.wait(20) == 3, ctl.stderr()
    last = ctl.stderr().strip().splitlines()[-1]
    assert "robot 3 never came up" in last and "no liveliness token from 3" in last, last
    assert not agents_of(ctl.pid) and all(a.alive() for a in agents)  # not ours to stop
    log = read_messages(ctl.log)
    assert not log.truncated and event(log, "fault")["reason"] == "startup"
    assert not commands(log, fleet, 1)  # nothing moved
    assert ctl.stdout() == ""


# --------------------------------------------------------------------------- refusing to start


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.process
def test_bad_config_exits_2_with_one_line(tmp_path):
    bad = write_config(tmp_path, "bad.yaml", rate_hz=-1)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-m", "fleet.cli.controller", "--config", str(bad)],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=30)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "rate_hz" in lines[0], proc.stderr
    assert proc.stdout == "" and not (tmp_path / "logs").exists()


@pytest.mark.parametrize("args, field", [
    ([], "--config"),
    (["--duration", "-3"], "--duration"),
    (["--law", "pid"], "--law"),
    (["--frobnicate"], "--frobnicate"),
    (["--listen", "tcp/127.0.0.1:0"], "--listen"),
])
def test_bad_flags_exit_2(tmp_path, capsys, args, field):
    config = write_config(tmp_path, network=PERFECT)
    argv = (["--config", str(config)] if args else []) + args
    assert main(argv) == 2
    assert field in _one_line_error(capsys)


@pytest.mark.parametrize("text, field", [
    ("robots: [\n", "YAML syntax error"),
    (None, "missing.yaml"),
    ("logging", "logging.mcap"),
])
def test_bad_files_exit_2(tmp_path, capsys, text, field):
    if text == "logging":
        path = write_config(tmp_path, logging={"mcap": "logs/{name}-{when}.mcap"})
    elif text is None:
        path = tmp_path / "missing.yaml"
    else:
        path = tmp_path / "bad.yaml"
        path.write_text(text)
    assert main(["--config", str(path)]) == 2
    assert field in _one_line_error(capsys)


@pytest.mark.process
def test_unwritable_log_exits_3_before_anything_moves(tmp_path, controller):
    config_path = write_config(tmp_path, network=PERFECT, fleet_id=unique_fleet_id())
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the log directory should be")
    ctl = controller(config_path, log=blocker / "sub" / "run.mcap")
    children: set[int] = set()
    while ctl.popen.poll() is None:
        children |= set(agents_of(ctl.pid).values())
        time.sleep(0.005)
    assert ctl.popen.returncode == 3
    assert not children, "agents were spawned"
    lines = ctl.stderr().strip().splitlines()
    assert len(lines) == 1 and "cannot write log" in lines[0] and "not-a-dir" in lines[0], lines
    assert ctl.stdout() == ""


# --------------------------------------------------------------------------- pure pieces


def test_tick_schedule_absolute_and_counts_missed():
    s = TickSchedule(100.0, 10.0, 10)
    assert s.take(100.0) == (0, 0.0)
    k, late = s.take(100.1004)  # late, but less than one period: runs
    assert k == 1 and late == pytest.approx(0.0004)
    k, late = s.take(100.45)  # ticks 2 and 3 more than one period late: skipped
    assert k == 4 and late == pytest.approx(0.05) and s.missed == 2
    assert s.next_time == pytest.approx(100.5)  # no drift from the late ticks
    assert s.take(101.2) is None and s.done and s.missed == 7
    assert s.end_time == pytest.approx(101.0)
    # a million ticks later, still on the grid
    big = TickSchedule(1.7e9, 10.0, 10**6)
    assert big.time_of(999_999) == 1.7e9 + 99_999.9


def test_log_paths_and_agent_endpoint(tmp_path):
    assert resolve_log_path("logs/{name}-{stamp}.mcap", "lab", now=0.0) == Path("logs/lab-19700101-000000.mcap")
    assert resolve_log_path("logs/{name}.mcap", "lab", tmp_path) == tmp_path / "lab.mcap"
    assert resolve_log_path("logs/{name}.mcap", "lab", tmp_path / "x.mcap") == tmp_path / "x.mcap"
    assert summary_path_for("logs/run-1.mcap") == Path("logs/run-1.summary.json")
    assert agent_endpoint("tcp/0.0.0.0:7447") == "tcp/127.0.0.1:7447"
    assert agent_endpoint("tcp/192.168.1.10:7447#iface=wlan0") == "tcp/192.168.1.10:7447"
    assert agent_endpoint("tcp/[::]:7447") == "tcp/[::1]:7447"


# --------------------------------------------------------------------------- scheduling priority


def test_a_refused_niceness_leaves_the_run_at_its_own_with_one_line(monkeypatch):
    """Without the privilege to lower its niceness the controller runs on at the one it has and
    says why in one line; None (runtime.nice: null) and the current value change nothing."""
    current = os.getpriority(os.PRIO_PROCESS, 0)
    calls = []

    def refuse(which, who, value):
        calls.append(value)
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "setpriority", refuse)
    nice, line = set_niceness(current - 3)
    assert nice == current and calls == [current - 3]
    assert line == (f"runtime.nice = {current - 3} not applied (Operation not permitted; lowering it needs root "
                    f"or CAP_SYS_NICE): running at nice {current}")
    assert set_niceness(None) == (current, None) and set_niceness(current) == (current, None)
    assert calls == [current - 3]


@pytest.mark.process
def test_the_niceness_is_set_before_the_agents_start_and_they_inherit_it():
    """A process that sets runtime.nice (here one step up: always permitted) runs at it, and a
    process it starts afterwards -- a spawned agent -- does too."""
    code = ("import os, subprocess, sys; from fleet.run.realtime import set_niceness; "
            "target = os.getpriority(os.PRIO_PROCESS, 0) + 1; nice, line = set_niceness(target); "
            "child = subprocess.run([sys.executable, '-c', 'import os; print(os.getpriority(os.PRIO_PROCESS, 0))'], "
            "capture_output=True, text=True, check=True).stdout.strip(); "
            "print(target, nice, line, child)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    target = int(out[0])
    assert out == [str(target), str(target), "None", str(target)]


# --------------------------------------------------------------------------- an overloaded controller

#: fleet-controller with the handling of every state, truth and link batch made ``pause`` seconds
#: slower (argv[1]) once the run has started: a controller on a machine too slow for its fleet,
#: without needing that machine (slow from the first sample, it would never catch up before its
#: start: tests/test_following.py). Its queue hands out slices of 8 samples, not 256: at 18 ms a
#: sample a full slice would hold the loop for 4.6 s, where a real one takes a few ms.
_SLOW_CONTROLLER = (
    "import sys, time; import fleet.run.loop as loop; import fleet.net.transport as transport; "
    "handle = loop.ControlLoop._handle_data; pause = float(sys.argv.pop(1)); "
    "loop.ControlLoop._handle_data = lambda self, items: "
    "(time.sleep(pause * len(items)) if self.phase == 'running' else None, handle(self, items))[1]; "
    "capacity, poll_s, _ = transport.ChannelQueue.__init__.__defaults__; "
    "transport.ChannelQueue.__init__.__defaults__ = (capacity, poll_s, 8); "
    "from fleet.cli.controller import main; sys.exit(main(sys.argv[1:]))"
)


def _run_wrapped(tmp_path, wrapper: str, pause_s: float, **runtime) -> tuple:
    """The lab run (perfect links, 4 s) through ``wrapper`` (its argv[1]: ``pause_s``): (process, summary, log)."""
    config = write_config(tmp_path, network=PERFECT, fleet_id=unique_fleet_id(), duration_s=4.0,
                          runtime={"max_state_age_s": 2.0, **runtime})
    log = tmp_path / "run.mcap"
    proc = subprocess.run([sys.executable, "-c", wrapper, str(pause_s), "--config", str(config),
                           "--log", str(log), "--json"], capture_output=True, text=True, timeout=90, cwd=tmp_path)
    assert "Traceback" not in proc.stderr and proc.stdout.strip(), proc.stderr
    return proc, json.loads(proc.stdout), log


def _assert_fault_stop(proc, summary, log, reason: str, line: str) -> None:
    """Exit 3 with ``line`` (a regular expression) last on stderr, ``reason`` in the summary and the
    log's fault event, every robot's stop confirmed."""
    assert proc.returncode == 3, proc.stderr
    assert re.fullmatch("fleet-controller: error: " + line, proc.stderr.strip().splitlines()[-1]), proc.stderr
    assert summary["stopped_by"] == reason
    fault = event(read_messages(log), "fault")
    assert fault["reason"] == reason and fault["phase"] == "running"
    assert event(read_messages(log), "stops_confirmed")["confirmed"]


@pytest.mark.process
@pytest.mark.parametrize("pause_s, code", [(0.018, 3), (0.002, 0)])
def test_a_controller_that_cannot_keep_up_stops_the_fleet_in_one_line(tmp_path, pause_s, code):
    """The lab's three robots send about 66 samples a second. At 18 ms a sample the controller
    takes them in more slowly than they come: it stops every robot with exit 3 and one line
    naming its own lag (behind for max_state_age_s, 2 s here: the states it takes ever later are
    then about 1 s old, not yet robots not following); the log and summary say ``overloaded``.
    At 2 ms a sample, the same run keeps up to its end."""
    proc, summary, log = _run_wrapped(tmp_path, _SLOW_CONTROLLER, pause_s)
    assert summary == json.loads(summary_path_for(log).read_text())
    if code == 3:
        _assert_fault_stop(proc, summary, log, "overloaded",
                           r"the controller cannot keep up with the samples of 3 robots: "
                           r"behind for \d+\.\d s \(runtime\.max_state_age_s = 2 s\); every robot stopped")
    else:
        assert proc.returncode == 0, proc.stderr
        assert summary["stopped_by"] == "completed" and summary["ticks"] == 40


#: fleet-controller whose loop stops for ``pause`` seconds (argv[1]) at its 15th tick, as a
#: process that gets no CPU does: no tick, no look at its queues meanwhile
_STALLING_CONTROLLER = (
    "import sys, time; import fleet.run.loop as loop; "
    "tick = loop.ControlLoop._tick; pause = float(sys.argv.pop(1)); "
    "loop.ControlLoop._tick = lambda self, now, k, late: (time.sleep(pause) if k == 15 else None, "
    "tick(self, now, k, late))[1]; "
    "from fleet.cli.controller import main; sys.exit(main(sys.argv[1:]))"
)


@pytest.mark.process
@pytest.mark.parametrize("pause_s, code", [(2.6, 3), (1.0, 0)])
def test_a_controller_whose_loop_stalls_stops_the_fleet_in_one_line_naming_the_stall(tmp_path, pause_s, code):
    """A loop that does not run for 2.6 s (max_state_age_s 2 s) finds its robots' states that old
    when it runs again: every robot stopped, exit 3, one line naming the stall rather than an
    overload (``stalled``). A 1 s stall is missed ticks, and the run goes on to its end (``on_breach:
    continue``: a second without commands can take the lab's formation past a bound)."""
    proc, summary, log = _run_wrapped(tmp_path, _STALLING_CONTROLLER, pause_s, on_breach="continue")
    if code == 3:
        _assert_fault_stop(proc, summary, log, "stalled",
                           r"the controller's loop stalled for 2\.\d s \(no CPU for it, blocked, or one step that "
                           r"long\): the states of its 3 robots are 2\.\d s old \(runtime\.max_state_age_s = 2 s\); "
                           r"every robot stopped")
    else:
        assert proc.returncode == 0, proc.stderr
        assert summary["stopped_by"] == "completed" and summary["missed_ticks"] >= 9


#: fleet-controller as an unprivileged user sees it: every change of niceness refused
_UNPRIVILEGED_CONTROLLER = (
    "import os, sys\n"
    "def refuse(*args):\n"
    "    raise PermissionError(1, 'Operation not permitted')\n"
    "os.setpriority = refuse\n"
    "from fleet.cli.controller import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


@pytest.mark.process
@pytest.mark.parametrize("runtime, lines", [({}, 1), ({"nice": -5}, 2)])
def test_a_refused_default_niceness_leaves_a_fault_one_line(tmp_path, runtime, lines):
    """Unprivileged, the default runtime.nice is refused without a word (the log's metadata has
    the niceness): a fault -- here the live view's port taken -- stays one line. A nice the
    configuration asks for and does not get is said, in one line before it."""
    import socket

    config = write_config(tmp_path, network=PERFECT, fleet_id=unique_fleet_id(), duration_s=1.0, runtime=runtime)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.run([sys.executable, "-c", _UNPRIVILEGED_CONTROLLER, "--config", str(config),
                               "--log", str(tmp_path / "run.mcap"), "--live", str(port)],
                              capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 3, proc.stderr
    got = proc.stderr.strip().splitlines()
    assert len(got) == lines and got[-1].startswith(f"fleet-controller: error: --live 127.0.0.1:{port}: "), got
    if lines == 2:
        assert got[0].startswith("fleet-controller: runtime.nice = -5 not applied (Operation not permitted")
