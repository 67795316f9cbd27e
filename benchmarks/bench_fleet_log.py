"""Benchmark fleet-log's reading speed on a 10-minute, 3-robot run log.

::

    python benchmarks/bench_fleet_log.py [--duration S] [--repeats R] [--config FILE] [--keep PATH]

The log is synthesised once with :func:`fleet.run.virtual.synthesize_log` in the real-time
controller's layout: per robot cmd, state, truth and link batches at 10 Hz (through the real
agent core and emulated Wi-Fi link of ``configs/wifi-typical.yaml``'s kind), one diagnostics
record per tick, run events, the config and summary attachments. Then, R times each:

- ``read_messages``: the crash-tolerant MCAP reader alone (records -> messages);
- ``read_log``: plus sorting by robot and parsing the JSON channels and the config;
- ``info``: read + channel and link statistics (decodes every cmd and link batch);
- ``summary``: read + the summary from the log (:func:`fleet.log.reader.summary_from_log`);
- ``export json`` / ``export csv``: read + re-encoding every message.

Prints, per step, the median wall time over the repeats and the rate in messages per second of
the log (messages / median time).

``--logs A.mcap,B.mcap`` measures recorded logs instead (e.g. a 300 s and a 30 min run of 100
robots): ``fleet-log summary`` and ``fleet-log info`` as processes, R times each, with their
median wall time, messages per second and peak memory (the child's maximum resident set, from
``wait4``), so memory can be compared across log lengths. The children write byte-code caches as
an installed package has them (``PYTHONDONTWRITEBYTECODE`` is dropped from their environment;
one warm-up run each, not counted), so start-up is a user's. ``--baseline DIR``: the same
commands from another checkout (e.g. ``git worktree add /tmp/base <commit>``), alternated run by
run with this one, a row each.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fleet.config import parse_config  # noqa: E402
from fleet.log.reader import export_csv, export_json_mcap, info_dict, read_log  # noqa: E402
from fleet.log.recorder import read_messages  # noqa: E402
from fleet.run.virtual import synthesize_log  # noqa: E402

NETWORK = {"downlink": {"delay_ms": 10, "jitter_ms": 5, "loss": 0.01},
           "uplink": {"delay_ms": 10, "jitter_ms": 5, "loss": 0.01}, "seed": 1}


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def run_cli(args: list[str], root: Path = REPO) -> tuple[float, float, float]:
    """Wall time [s], peak resident memory [MB] (the largest process: a split read's helper
    included) and CPU time [s] (both processes) of ``python -m fleet.cli.log ARGS`` from the
    checkout at ``root``."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli.log", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env=env, cwd=root)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"bench: fleet-log {' '.join(args)} failed: {proc.stderr.read().decode()[-400:]}")
    return wall, usage.ru_maxrss / 1024, usage.ru_utime + usage.ru_stime


def bench_logs(paths: list[str], repeats: int, baseline: str | None = None) -> int:
    from fleet.log.mcapscan import scan_mcap

    class Count:  # a scan sink that only counts messages
        n = 0

        def header(self, *a):
            pass

        schema = channel = attachment = metadata_record = header

        def message(self, *a):
            Count.n += 1

    # (checkout, options before the command): this one as a user runs it (a log read on two
    # processes where there are two cores), and on one
    roots = {"this checkout": (REPO, []), "this checkout, --jobs 1": (REPO, ["--jobs", "1"])}
    if baseline:
        roots["baseline " + Path(baseline).name] = (Path(baseline).resolve(), [])
    print(f"| log | size | messages | command | code | median s | messages/s | CPU s | peak memory |  ({repeats} runs)")
    print("|---|---:|---:|---|---|---:|---:|---:|---:|")
    for path in paths:
        Count.n = 0
        scan_mcap(path, Count())
        n, size = Count.n, Path(path).stat().st_size / 1e6
        for command in ("summary", "info"):
            runs: dict[str, list[tuple[float, float, float]]] = {name: [] for name in roots}
            for root, options in roots.values():  # warm-up: byte-code caches written
                run_cli([*options, command, path], root)
            for _ in range(repeats):
                for name, (root, options) in roots.items():
                    runs[name].append(run_cli([*options, command, path], root))
            for name, done in runs.items():
                wall = statistics.median(w for w, _, _ in done)
                mem = max(m for _, m, _ in done)
                cpu = statistics.median(c for _, _, c in done)
                print(f"| {Path(path).name} | {size:.0f} MB | {n:,} | {command} | {name} | {wall:.1f} "
                      f"| {n / wall:,.0f} | {cpu:.1f} | {mem:.0f} MB |")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=600.0, help="run length of the log [s]")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--config", default=str(REPO / "configs" / "lab.yaml"))
    parser.add_argument("--keep", help="also copy the synthesised log here")
    parser.add_argument("--logs", help="comma-separated recorded logs: fleet-log summary/info as processes")
    parser.add_argument("--baseline", help="with --logs: another checkout's fleet-log, alternated with this one")
    args = parser.parse_args(argv)
    if args.logs:
        return bench_logs(args.logs.split(","), args.repeats, args.baseline)

    raw = yaml.safe_load(Path(args.config).read_text())
    raw["network"] = NETWORK
    text = yaml.safe_dump(raw, sort_keys=False)
    config = parse_config(yaml.safe_load(text), text)
    with tempfile.TemporaryDirectory(prefix="bench-fleet-log-") as tmp:
        tmpdir = Path(tmp)
        log_path = tmpdir / "run.mcap"
        t_syn = timed(lambda: synthesize_log(log_path, config, duration_s=args.duration))
        if args.keep:
            shutil.copy(log_path, args.keep)
        size = log_path.stat().st_size
        n = len(read_messages(log_path).messages)
        counts = read_log(log_path).contents.counts
        print(f"log: {args.duration:g} s, {config.n} robots, {n} messages, {size / 1e6:.2f} MB "
              f"(synthesised in {t_syn:.1f} s)")
        per_kind: dict[str, int] = {}
        for topic, c in counts.items():
            kind = topic.rsplit("/", 1)[-1]
            per_kind[kind] = per_kind.get(kind, 0) + c
        print("messages by kind: " + ", ".join(f"{k} {v}" for k, v in sorted(per_kind.items())))

        steps = {
            "read_messages": lambda: read_messages(log_path),
            "read_log": lambda: read_log(log_path),
            "info": lambda: info_dict(read_log(log_path)),
            "summary": lambda: read_log(log_path).summary(),
            "export json": lambda: export_json_mcap(read_log(log_path), tmpdir / "out.mcap"),
            "export csv": lambda: export_csv(read_log(log_path), tmpdir / "csv"),
        }
        results = {}
        for name, fn in steps.items():
            fn()  # warm-up (imports, page cache)
            times = [timed(fn) for _ in range(args.repeats)]
            results[name] = times

    print(f"\n{'step':<16} {'median s':>10} {'min s':>9} {'max s':>9} {'messages/s':>12}   ({args.repeats} runs)")
    for name, times in results.items():
        med = statistics.median(times)
        print(f"{name:<16} {med:>10.3f} {min(times):>9.3f} {max(times):>9.3f} {n / med:>12,.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
