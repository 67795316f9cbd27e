"""fleet-stress on real processes: a ``dask scheduler`` and two ``dask worker`` processes on
loopback give the local pool's rows; a worker killed mid-sweep still gives every row once; a
LocalCluster (``--scheduler local``) gives them too; SIGINT writes a partial sweep that
``--resume`` completes by running only the missing conditions; importing the sweep does not
import Dask.

The grid: 2 laws x 3 latencies x 2 losses x 1 seed = 12 runs of 6 s of virtual time (about
0.2 s a run for the paper's law, 0.4 s with compensation, on the 2-core CI machine)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from conftest import LAB_CONFIG, REPO, _env, free_port
from test_stress import TIMING_COLUMNS

from fleet.cli.stress import main
from fleet.run import cluster, stress

distributed = pytest.importorskip("distributed")  # the test extra installs it; pip install '.[cluster]'

pytestmark = pytest.mark.process

LAB = str(LAB_CONFIG)
LAWS = ("fixed_time_ppc", "fixed_time_ppc+compensation")
GRID = ["--law", ",".join(LAWS), "--latency-ms", "0,100,200", "--loss", "0,0.1", "--seeds", "1", "--duration", "6"]
N = 12


def _strip_timing(path: Path) -> str:
    """results.json without the lines of the timing columns (what must be byte-identical)."""
    return "\n".join(line for line in path.read_text().splitlines()
                     if not any(f'"{c}"' in line for c in TIMING_COLUMNS))


def _untimed(rows) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in rows]


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> Path:
    """The grid on the local process pool (2 workers): the reference."""
    out = tmp_path_factory.mktemp("local")
    assert main(["--config", LAB, *GRID, "--jobs", "2", "--out", str(out), "--quiet", "--no-figures"]) == 0
    return out


@dataclass
class DaskCluster:
    address: str
    scheduler: subprocess.Popen
    workers: list[subprocess.Popen]
    client: object = None  # a monitoring client (which worker is busy), not the sweep's
    logs: list[Path] = field(default_factory=list)

    def worker_process(self, address: str) -> subprocess.Popen:
        pid = self.client.run(os.getpid, workers=[address])[address]
        (proc,) = [p for p in self.workers if p.pid == pid]
        return proc


@pytest.fixture
def dask_cluster(tmp_path):
    """``dask scheduler`` on a free loopback port and two single-threaded ``dask worker``
    processes (no nanny: a killed worker stays dead), started in an empty folder; torn down
    whatever happens."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    home = tmp_path / "workers"
    home.mkdir()
    env = _env()
    procs: list[subprocess.Popen] = []
    logs = [tmp_path / f"{name}.log" for name in ("scheduler", "worker-1", "worker-2")]

    def start(args: list[str], log: Path) -> subprocess.Popen:
        with open(log, "wb") as f:
            proc = subprocess.Popen([sys.executable, "-m", *args], stdin=subprocess.DEVNULL, stdout=f, stderr=f,
                                    env=env, cwd=home)
        procs.append(proc)
        return proc

    client = None
    try:
        scheduler = start(["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port),
                           "--no-dashboard"], logs[0])
        workers = [start(["distributed.cli.dask_worker", address, "--nworkers", "1", "--nthreads", "1", "--no-nanny",
                          "--host", "127.0.0.1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0",
                          "--death-timeout", "60", "--local-directory", str(home)], log) for log in logs[1:]]
        client = distributed.Client(address, timeout=60, set_as_default=False)
        client.wait_for_workers(2, timeout=60)
        yield DaskCluster(address, scheduler, workers, client, logs)
    finally:
        if client is not None:
            client.close()
        for proc in reversed(procs):  # the workers, then the scheduler
            if proc.poll() is None:
                proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


def test_a_sweep_on_a_dask_cluster_gives_the_local_rows(dask_cluster, local_run, tmp_path, monkeypatch, capsys):
    """The configuration is given by a relative path that the workers (in another folder)
    cannot open: it travels as text with each task."""
    client_dir = tmp_path / "client"
    client_dir.mkdir()
    (client_dir / "lab.yaml").write_text(LAB_CONFIG.read_text())
    monkeypatch.chdir(client_dir)
    assert main(["--config", "lab.yaml", *GRID, "--scheduler", dask_cluster.address, "--out", "cluster",
                 "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert f"running on the Dask cluster at {dask_cluster.address} (2 workers, 2 threads)" in err
    assert len(re.findall(rf"^fleet-stress: \d+/{N} ", err, re.M)) == N  # progress: one line per finished run
    out = client_dir / "cluster"
    assert _strip_timing(out / "results.json") == _strip_timing(local_run / "results.json")
    rows = json.loads((out / "results.json").read_text())
    assert len(rows) == N and not any(r["fault"] for r in rows)
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["partial"] is False and meta["executor"].startswith("the Dask cluster at")
    assert meta["config_hash"] == json.loads((local_run / "sweep.json").read_text())["config_hash"]


def test_killing_a_worker_mid_sweep_still_gives_every_row_once(dask_cluster, local_run):
    """Once the first row is back, kill -9 a worker that holds conditions: they run again on the
    other worker, and every condition is reported and written exactly once."""
    sweep = stress.Sweep(LAB, LAWS, (0, 100, 200), (0, 0.1), seeds=1, duration_s=6.0)
    reported: list[int] = []
    killed: dict = {}

    def on_done(i: int, _row: dict) -> None:
        reported.append(i)
        if killed:
            return
        busy = [(a, keys) for a, keys in dask_cluster.client.processing().items() if keys]
        if busy:
            address, keys = busy[0]
            proc = dask_cluster.worker_process(address)
            proc.kill()
            killed.update(address=address, lost=keys, code=proc.wait(10), after=len(reported))

    with cluster.dask_backend(dask_cluster.address) as backend:
        assert backend.slots == 2
        result = stress.run_sweep(sweep, on_done=on_done, backend=backend)
    assert killed, "no worker held a condition when a row came back"
    assert killed["code"] == -signal.SIGKILL and killed["lost"] and killed["after"] < N
    remaining = dask_cluster.client.nthreads()
    assert len(remaining) == 1 and killed["address"] not in remaining  # the rest ran on the other worker
    assert sorted(reported) == list(range(N))  # each condition once
    assert not result.partial and len(result.rows) == N and not any(r["fault"] for r in result.rows)
    assert _untimed(result.rows) == _untimed(json.loads((local_run / "results.json").read_text()))


def test_scheduler_local_runs_the_sweep_on_a_local_cluster(local_run, tmp_path, capsys):
    out = tmp_path / "localcluster"
    assert main(["--config", LAB, *GRID, "--scheduler", "local", "--jobs", "2", "--out", str(out),
                 "--no-figures"]) == 0
    assert "running on a Dask LocalCluster (2 workers, 2 threads)" in capsys.readouterr().err
    assert _strip_timing(out / "results.json") == _strip_timing(local_run / "results.json")


def test_sigint_writes_a_partial_sweep_and_resume_runs_only_the_missing_conditions(local_run, tmp_path, capsys):
    """fleet-stress (local pool) gets SIGINT once it reports its first finished run; it writes
    what finished, marked partial, exits 130 with one error line; --resume then runs only the
    conditions missing, keeps the rows it had, and ends with the full table."""
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "fleet.cli.stress", "--config", LAB, *GRID, "--jobs", "2", "--out", str(out),
           "--no-figures"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env=_env(), cwd=REPO)
    try:
        first = proc.stderr.readline()
        assert first.startswith(f"fleet-stress: 1/{N} "), first
        proc.send_signal(signal.SIGINT)
        rest = proc.stderr.read()
        code = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    lines = [first.strip(), *rest.strip().splitlines()]
    assert code == 130
    meta = json.loads((out / "sweep.json").read_text())
    k = meta["runs"]
    assert meta["partial"] is True and meta["stopped_by"] == "SIGINT" and 1 <= k < N
    assert lines[-1] == (f"fleet-stress: error: interrupted by SIGINT: {k} of {N} runs written to {out} as partial; "
                         f"--resume {out} runs the other {N - k}")
    assert all(re.match(rf"fleet-stress: \d+/{N} ", line) for line in lines[:-1]) and len(lines) == k + 1
    partial_rows = json.loads((out / "results.json").read_text())
    assert len(partial_rows) == k and len(set(meta["runs_done"])) == k
    assert f"**partial: {k} of {N} runs finished** (stopped by SIGINT)" in (out / "report.md").read_text()

    assert main(["--config", LAB, *GRID, "--jobs", "2", "--resume", str(out), "--no-figures"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len([line for line in err if re.match(rf"fleet-stress: \d+/{N} ", line)]) == N - k
    assert f"{N} runs in " in err[-1] and f"({N - k} run now, {k} reused from {out / 'results.json'})" in err[-1]
    assert _strip_timing(out / "results.json") == _strip_timing(local_run / "results.json")
    rows = json.loads((out / "results.json").read_text())
    by_name = dict(zip(json.loads((out / "sweep.json").read_text())["runs_done"], rows))
    assert [by_name[name] for name in meta["runs_done"]] == partial_rows  # kept as they were, timing and all
    assert json.loads((out / "sweep.json").read_text())["partial"] is False


def test_importing_the_sweep_does_not_import_dask():
    code = ("import sys, fleet.run.stress, fleet.run.cluster, fleet.cli.stress; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    proc = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, env=_env(),
                          cwd=REPO, timeout=60)
    assert proc.stdout.strip() == "[]"


def test_an_unreachable_scheduler_is_exit_3_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 2.0)
    out = tmp_path / "o"
    address = f"tcp://127.0.0.1:{free_port()}"  # nobody listens there
    assert main(["--config", LAB, *GRID, "--scheduler", address, "--out", str(out), "--quiet"]) == 3
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(f"fleet-stress: error: --scheduler {address}: no Dask scheduler answered")
    assert not out.exists()  # nothing starts without the cluster
