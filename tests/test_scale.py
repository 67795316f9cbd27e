"""Many robots per agent process (robot-agent --ids, fleet-controller --robots-per-agent) and the
id-list syntax; the controller's refusal to wait for remote agents it gave no endpoint."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import REPO, unique_fleet_id, write_config

from fleet.cli.controller import main as controller_main
from fleet.idlist import format_id_list, parse_id_list
from fleet.log.layout import EVENTS_TOPIC
from fleet.log.recorder import read_messages
from fleet.run.agents import AgentProcesses

PERFECT = {"downlink": {"delay_ms": 0, "jitter_ms": 0, "loss": 0.0},
           "uplink": {"delay_ms": 0, "jitter_ms": 0, "loss": 0.0}, "seed": 1}


@pytest.mark.parametrize("text, ids", [
    ("1-5", (1, 2, 3, 4, 5)), ("1,3,5-7", (1, 3, 5, 6, 7)), ("7", (7,)), (" 3, 2 ,1", (3, 2, 1)),
    ("10-12,1-2", (10, 11, 12, 1, 2)),
])
def test_id_lists_read_and_write_back(text, ids):
    assert parse_id_list(text) == ids
    assert parse_id_list(format_id_list(ids)) == ids


@pytest.mark.parametrize("text, match", [
    ("", "expected robot ids"), ("1,,2", "empty item"), ("a", "'a' is not an id"), ("0", "positive"),
    ("5-3", "A <= B"), ("1-3,2", "robot 2 is listed twice"), ("1-1000000", "more than 100000"),
])
def test_bad_id_lists_name_the_item(text, match):
    with pytest.raises(ValueError, match=match):
        parse_id_list(text)


def test_grouped_agent_commands():
    agents = AgentProcesses("c.yaml", [1, 2, 3, 4, 5, 9, 10], "tcp/127.0.0.1:1", parent_pid=1, robots_per_agent=3)
    assert agents.groups == [(1, 2, 3), (4, 5, 9), (10,)]
    commands = [agents.command(g) for g in agents.groups]
    assert commands[0][commands[0].index("--ids") + 1] == "1-3"
    assert commands[1][commands[1].index("--ids") + 1] == "4-5,9"
    assert commands[2][commands[2].index("--id") + 1] == "10" and "--ids" not in commands[2]
    with pytest.raises(ValueError):
        AgentProcesses("c.yaml", [1], "tcp/127.0.0.1:1", robots_per_agent=0)


@pytest.mark.process
def test_one_agent_process_serves_three_robots(tmp_path):
    """--robots-per-agent 3: one robot-agent process (--ids 1-3) drives the 3 s lab run."""
    config = write_config(tmp_path, network=PERFECT, fleet_id=unique_fleet_id(), duration_s=3.0)
    log_path = tmp_path / "run.mcap"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    proc = subprocess.run([sys.executable, "-m", "fleet.cli.controller", "--config", str(config), "--quiet",
                           "--robots-per-agent", "3", "--log", str(log_path)],
                          capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["ticks"] == 30 and summary["missed_ticks"] == 0
    assert not any(summary["violations"].values()) and summary["delivery_ratio"] == 1.0
    log = read_messages(log_path)
    events = [m.decode() for m in log.topic(EVENTS_TOPIC)]
    pids = next(e for e in events if e["event"] == "agents_spawned")["pids"]
    assert sorted(pids) == ["1", "2", "3"] and len(set(pids.values())) == 1  # one process
    exited = next(e for e in events if e["event"] == "agents_exited")["codes"]
    assert exited == {"1": 0, "2": 0, "3": 0}
    for rid in ("1", "2", "3"):
        assert summary["link"][rid]["states_in_run"] >= 25


def test_no_spawn_needs_an_endpoint(tmp_path, capsys):
    config = write_config(tmp_path, network=PERFECT)
    assert controller_main(["--config", str(config), "--no-spawn"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--listen: with --no-spawn" in err[0], err


@pytest.mark.parametrize("value", ["0", "-2", "x"])
def test_robots_per_agent_must_be_positive(tmp_path, capsys, value):
    config = write_config(tmp_path, network=PERFECT)
    assert controller_main(["--config", str(config), "--robots-per-agent", value]) == 2
    assert "--robots-per-agent" in capsys.readouterr().err


@pytest.mark.process
def test_agent_ids_errors_exit_2(tmp_path):
    config = write_config(tmp_path, network=PERFECT)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    for args, match in ((["--ids", "1-5"], "--ids: no robots 4-5 in the configuration"),
                        (["--ids", "1,x"], "'x' is not an id"),
                        (["--id", "1", "--ids", "2"], "not allowed with argument")):
        proc = subprocess.run([sys.executable, "-m", "robot_agent.cli", "--config", str(config), *args],
                              capture_output=True, text=True, timeout=30, env=env)
        assert proc.returncode == 2 and match in proc.stderr, (args, proc.stderr)


@pytest.mark.process
@pytest.mark.parametrize("module", ["fleet.cli.controller", "robot_agent.cli", "emulator.firmware"])
def test_a_process_of_the_project_runs_one_blas_thread(module):
    # OpenBLAS starts a worker thread per core when numpy loads; in a 10 Hz loop of small
    # matrices the worker only spins beside the tick. The project's modules ask for one thread
    # before numpy loads (the user's own setting wins).
    code = f"import {module}, numpy, os; print(os.environ['OPENBLAS_NUM_THREADS'], len(os.listdir('/proc/self/task')))"
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.split() == ["1", "1"]
    bare = subprocess.run([sys.executable, "-c", "import numpy, os; print(len(os.listdir('/proc/self/task')))"],
                          env=env, capture_output=True, text=True, check=True, cwd=REPO)
    assert int(bare.stdout) > 1 or os.cpu_count() == 1  # numpy alone starts the worker
    mine = subprocess.run([sys.executable, "-c", code], env={**env, "OPENBLAS_NUM_THREADS": "2"},
                          capture_output=True, text=True, check=True, cwd=REPO)
    assert mine.stdout.split()[0] == "2"
