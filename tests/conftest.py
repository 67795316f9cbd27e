"""Shared test fixtures: free loopback ports, loopback Zenoh configs, robot-agent subprocesses.

Every test that needs Zenoh uses explicit ``tcp/127.0.0.1:PORT`` endpoints with multicast
scouting off (CI has no network and no multicast) and starts every process it needs.
"""

from __future__ import annotations

import copy
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
LAB_CONFIG = REPO / "configs" / "lab.yaml"

# Used when configs/lab.yaml is absent: the example of shared/CONTRACTS.md section 2.
_FALLBACK_LAB: dict[str, Any] = {
    "name": "lab-triangle",
    "fleet_id": "lab",
    "duration_s": 65.0,
    "rate_hz": 10.0,
    "robots": [
        {"id": 1, "pose": [0.95, 0.6, 0.0]},
        {"id": 2, "pose": [0.0, 0.0, 0.0]},
        {"id": 3, "pose": [0.75, -0.5, 0.0]},
    ],
    "robot_model": "amigobot",
    "formation": {"edges": [[1, 2], [1, 3], [2, 3]], "distances": [1.0, 1.0, 1.0]},
    "reference_velocity": ["0.1", "0.1*cos(0.1*t)"],
    "logging": {"mcap": "logs/{name}-{stamp}.mcap"},
}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    """The loopback Zenoh endpoint of ``port``."""
    return f"tcp/127.0.0.1:{port}"


def loopback_zenoh_config(listen_port: int | None = None, connect_ports: Sequence[int] = (),
                          extra: Mapping[str, Any] | None = None):
    """A peer configuration listening/connecting on loopback only, no scouting."""
    from fleet.net.transport import zenoh_config

    return zenoh_config(
        listen=[endpoint(listen_port)] if listen_port is not None else [],
        connect=[endpoint(p) for p in connect_ports],
        extra=extra,
    )


def lab_raw() -> dict[str, Any]:
    """The lab configuration as a mapping (configs/lab.yaml, or the contract's example)."""
    if LAB_CONFIG.exists():
        return yaml.safe_load(LAB_CONFIG.read_text())
    return copy.deepcopy(_FALLBACK_LAB)


def synthetic_lab_log(path: Path, network: dict, duration_s: float, chunk_size: int) -> Path:
    """A log synthesised in the controller's layout (:func:`fleet.run.virtual.synthesize_log`) of
    the lab configuration over ``network``."""
    from fleet.config import parse_config
    from fleet.run.virtual import synthesize_log

    raw = lab_raw()
    raw["network"] = network
    text = yaml.safe_dump(raw, sort_keys=False)
    return synthesize_log(path, parse_config(yaml.safe_load(text), text), duration_s=duration_s,
                          chunk_size=chunk_size)


#: ``runtime.claim_window_s`` of the configurations tests write: a controller's claim of the fleet
#: waits this long before it spawns agents (the default, 0.5 s, is for a LAN; tokens cross loopback
#: in milliseconds). tests/test_exclusive.py, which tests the claim, keeps the default.
TEST_CLAIM_WINDOW_S = 0.1


def write_config(directory: Path, name: str = "test.yaml", *, network: Mapping[str, Any] | None = None,
                 fleet_id: str | None = None, **top_level: Any) -> Path:
    """Write a copy of the lab config with a ``network`` block and top-level overrides (a
    ``runtime`` block is merged with ``claim_window_s`` = :data:`TEST_CLAIM_WINDOW_S`)."""
    raw = lab_raw()
    raw.pop("network", None)
    if network is not None:
        raw["network"] = dict(network)
    if fleet_id is not None:
        raw["fleet_id"] = fleet_id
    runtime = top_level.pop("runtime", None)
    raw.update(top_level)
    raw["runtime"] = {"claim_window_s": TEST_CLAIM_WINDOW_S, **(raw.get("runtime") or {}), **(runtime or {})}
    path = directory / name
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def unique_fleet_id(prefix: str = "t") -> str:
    """A fleet id no other test (or concurrent run on this host) uses."""
    return f"{prefix}{os.getpid()}x{time.monotonic_ns() % 10**9}"


class AgentProcess:
    """A running ``robot-agent`` subprocess with its stderr captured in a file."""

    def __init__(self, popen: subprocess.Popen, stderr_path: Path, robot_id: int) -> None:
        self.popen = popen
        self.stderr_path = stderr_path
        self.robot_id = robot_id

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stderr(self) -> str:
        try:
            return self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""

    def terminate(self, timeout: float = 5.0) -> int:
        """SIGTERM, wait; SIGKILL if it does not exit in ``timeout`` s. Returns the exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                return self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
        return self.popen.wait(5.0)

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
        try:
            self.popen.wait(5.0)
        except subprocess.TimeoutExpired:
            pass


def agent_command(config: Path, robot_id: int, *, connect: Sequence[str] = (), listen: Sequence[str] = (),
                  extra_args: Sequence[str] = ()) -> list[str]:
    cmd = [sys.executable, "-m", "robot_agent.cli", "--config", str(config), "--id", str(robot_id)]
    if connect:
        cmd += ["--connect", *connect]
    if listen:
        cmd += ["--listen", *listen]
    return cmd + list(extra_args)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


@pytest.fixture
def spawn_agent(tmp_path_factory) -> Iterator:
    """``spawn_agent(config, robot_id, connect=[...], listen=[...], extra_args=[...]) -> AgentProcess``.

    Every agent spawned is terminated (SIGTERM, then SIGKILL) at teardown.
    """
    procs: list[AgentProcess] = []
    logdir = tmp_path_factory.mktemp("agent-logs")

    def spawn(config: Path, robot_id: int, **kwargs: Any) -> AgentProcess:
        stderr_path = logdir / f"agent-{robot_id}-{len(procs)}.stderr"
        with open(stderr_path, "wb") as err:
            popen = subprocess.Popen(agent_command(config, robot_id, **kwargs), stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=err, env=_env(), cwd=REPO)
        proc = AgentProcess(popen, stderr_path, robot_id)
        procs.append(proc)
        return proc

    yield spawn
    for proc in procs:
        proc.terminate(timeout=3.0)


def run_python(code: str, *args: str, **kwargs: Any) -> subprocess.Popen:
    """Start ``python -c code args...`` with the repository importable."""
    return subprocess.Popen([sys.executable, "-c", code, *args], env=_env(), cwd=REPO, **kwargs)


def agent_children(parent: int) -> dict[int, list[str]]:
    """pid -> command line of every robot-agent process whose parent is ``parent`` (from /proc;
    one robot or a group)."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(") ", 1)[1].split()[1])
            if ppid != parent:
                continue
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                argv = f.read().decode().split("\0")
        except (OSError, IndexError, ValueError):
            continue
        if "robot_agent.cli" in argv:
            found[int(entry)] = argv
    return found


def wait_until(predicate, timeout: float, interval: float = 0.02) -> bool:
    """Poll ``predicate()`` until true or ``timeout`` s; returns its last value."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval)
