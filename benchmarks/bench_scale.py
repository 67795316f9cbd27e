"""Benchmark scale (issue 8): real-time runs of 10, 50 and 100 robots, and the law up to 10,000.

::

    python benchmarks/bench_scale.py [--robots 10,50,100] [--duration 30] [--robots-per-agent 25]
                                     [--repeats 1] [--law-robots 10,100,1000,10000]
                                     [--law-repeats 200] [--skip-realtime] [--skip-law]

**Real time.** Per size N and repeat: a generated formation (``triangulated_grid``, spacing
1.5 m, the lab's gains, perfect links so the numbers are the software's) is run by the real
``fleet-controller`` for ``--duration`` seconds (default 30), spawning ``ceil(N / K)``
``robot-agent`` processes of K = ``--robots-per-agent`` robots each (one Zenoh session per
process). Measured:

- missed ticks and tick lateness p99 (tick start - t0 - k / rate_hz): the run's summary;
- controller -> agent latency p99: each command's ``delayed`` link event time (the agent's
  receive time, stamped in its subscriber callback) minus the command's ``stamp`` (one per
  tick, taken after the law and before the N puts), from the log; and minus the command's log
  time (taken just before its own put), which leaves out the fan-out of the commands before it;
- CPU: utime + stime (``/proc/PID/stat``) of the controller and of every agent process over a
  steady window (from 1 s after "all robots up" to 1.5 s before the end), as % of one core,
  per robot = (controller + agents) / N.

**Law.** Per size, the compute time of one tick in virtual time (no I/O, no clock): the
paper's law on the generated formation's initial poses, called directly
(``FixedTimePPC.__call__``), through ``FormationController.compute`` (law + limits, the
configuration's reference velocity) and, for the whole controller tick,
``ControllerCore.control`` + ``encode`` (newest poses gathered from per-robot links, one
msgpack command per robot). The baseline law too. Median of ``--law-repeats`` calls.

Prints tables (medians over repeats); ``--json FILE`` writes the numbers. Goals: 100 robots at
10 Hz with no missed tick and lateness p99 < 5 ms; the law linear in edges, < 10 ms at 10,000.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _timing import median_wall  # noqa: E402
from sched_sample import report as sched_report  # noqa: E402
from stall_dump import STALL_S  # noqa: E402

from fleet.config import parse_config  # noqa: E402
from fleet.control.formation import FormationController  # noqa: E402
from fleet.log.layout import DIAGNOSTICS_TOPIC  # noqa: E402
from fleet.log.recorder import read_messages  # noqa: E402
from fleet.net import wire  # noqa: E402
from fleet.run.core import ControllerCore  # noqa: E402

CLK_TCK = os.sysconf("SC_CLK_TCK")
PERFECT = {"downlink": {"delay_ms": 0, "jitter_ms": 0, "loss": 0.0},
           "uplink": {"delay_ms": 0, "jitter_ms": 0, "loss": 0.0}, "seed": 1}


#: The lossy Wi-Fi of issue 13's compensated runs: 100 +- 20 ms and 2 % loss both ways.
LOSSY = {"downlink": {"delay_ms": 100, "jitter_ms": 20, "loss": 0.02},
         "uplink": {"delay_ms": 100, "jitter_ms": 20, "loss": 0.02}}


def raw_config(n: int, name: str, network: dict | None = None, seed: int = 1, compensation: bool = False) -> dict:
    raw = yaml.safe_load((REPO / "configs" / "lab.yaml").read_text())
    raw.pop("robots", None)
    raw["name"] = name
    raw["fleet_id"] = f"{name}x{os.getpid()}"
    raw["formation"] = {"generate": "triangulated_grid", "n": n, "spacing": 1.5}
    raw["network"] = {**(network or PERFECT), "seed": seed}
    raw["runtime"] = {"startup_timeout_s": 120.0}
    if compensation:
        raw.setdefault("controller", {})["latency_compensation"] = {"enabled": True}
    return raw


def agents_for(n: int, per_agent: int | None) -> int:
    """Robots per agent process: the option, or 25 up to 100 robots and a quarter of the fleet above."""
    return per_agent if per_agent else max(25, -(-n // 4))


# --------------------------------------------------------------------------- /proc


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of ``pid`` [s], None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(") ", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def children(parent: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(") ", 1)[1].split()[1]) == parent:
                        out.append(int(entry))
            except (OSError, IndexError, ValueError):
                pass
    return out


def snapshot(ctl: int, agents: list[int]) -> tuple[float, float, float]:
    """(wall time, controller CPU s, agents' CPU s); a process gone counts NaN (a run that stopped
    early takes its agents down before the controller: their CPU over the window is unknown)."""
    t = time.monotonic()
    ctl_s = cpu_seconds(ctl)
    agent_s = [cpu_seconds(p) for p in agents]
    return (t, math.nan if ctl_s is None else ctl_s,
            math.nan if None in agent_s else sum(agent_s))


# --------------------------------------------------------------------------- real time


def pct(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, float), q)) if len(values) else math.nan


def latencies_ms(log, fleet_id: str, ids) -> tuple[list[float], list[float]]:
    """Per command: agent receive time - stamp, and agent receive time - the command's log time
    (taken just before its put: without the fan-out of the commands sent before it) [ms]."""
    from_stamp, from_put = [], []
    for rid in ids:
        sent = {}
        for m in log.topic(wire.cmd_key(fleet_id, rid)):
            cmd = wire.decode_command(m.data)
            sent[cmd.seq] = (cmd.stamp, m.log_time_s)
        for m in log.topic(wire.link_key(fleet_id, rid)):
            for ev in wire.decode_link_batch(m.data)["events"]:
                if ev["event"] == "delayed" and ev["seq"] in sent:
                    stamp, put = sent[ev["seq"]]
                    from_stamp.append(1e3 * (ev["t"] - stamp))
                    from_put.append(1e3 * (ev["t"] - put))
    return from_stamp, from_put


def run_realtime(n: int, duration: float, per_agent: int, workdir: Path, network: dict | None = None,
                 seed: int = 1, compensation: bool = False, busy: int = 0) -> dict:
    """One real-time run; ``busy`` processes (``yes > /dev/null``) run beside it."""
    tag = f"scale{n}{'c' if compensation else ''}s{seed}b{busy}"
    raw = raw_config(n, tag, network, seed, compensation)
    cfg = workdir / f"{tag}.yaml"
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    log_path = workdir / f"{tag}.mcap"
    err_path, out_path = workdir / f"{tag}.stderr", workdir / f"{tag}.stdout"
    hogs = [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) for _ in range(busy)]
    try:
        return _run_realtime(n, duration, per_agent, raw, cfg, log_path, err_path, out_path) | {
            "law": "fixed_time_ppc+compensation" if compensation else "fixed_time_ppc",
            "link": "perfect" if network is None else "100+-20 ms, 2 % loss", "seed": seed, "busy": busy}
    finally:
        for h in hogs:
            h.kill()
            h.wait()


#: ``--sched-sample``: ``sched_sample.py`` beside every controller (its threads' states, and
#: kernel stacks while uninterruptible, every 5 ms: ``<run>.sched.json`` beside its log)
SCHED_SAMPLE = False

#: ``--stall-dumps``: run the controller through ``stall_dump.py`` (its threads' stacks written to
#: ``<run>.stalls.txt`` whenever its loop is quiet for ``stall_dump.STALL_S``)
STALL_DUMPS = False


def _run_realtime(n, duration, per_agent, raw, cfg, log_path, err_path, out_path) -> dict:
    workdir = cfg.parent
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    dump_path = log_path.with_suffix(".stalls.txt")
    launcher = [str(Path(__file__).with_name("stall_dump.py")), str(dump_path)] if STALL_DUMPS else ["-m",
                                                                                                   "fleet.cli.controller"]
    cmd = [sys.executable, *launcher, "--config", str(cfg), "--duration", repr(duration),
           "--log", str(log_path), "--robots-per-agent", str(per_agent)]
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=env, cwd=workdir)
    sched_path = log_path.with_suffix(".sched.json")
    sampler = subprocess.Popen([sys.executable, str(Path(__file__).with_name("sched_sample.py")), str(proc.pid),
                                str(sched_path)]) if SCHED_SAMPLE else None
    try:
        deadline = time.monotonic() + 180
        while "all robots up" not in err_path.read_text(errors="replace"):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"bench: the {n}-robot run did not start:\n{err_path.read_text()}")
            time.sleep(0.02)
        t_up = time.monotonic()
        time.sleep(1.0)
        agents = children(proc.pid)
        a = snapshot(proc.pid, agents)
        end = t_up + duration - 1.5
        while time.monotonic() < end and proc.poll() is None:  # a run that stops early: no CPU figures
            time.sleep(0.1)
        b = snapshot(proc.pid, agents) if proc.poll() is None else None
        code = proc.wait(duration + 120)
    finally:
        if proc.poll() is None:
            proc.kill()
    try:
        summary = json.loads(out_path.read_text())
    except json.JSONDecodeError:
        raise SystemExit(f"bench: the {n}-robot run exited {code}:\n{err_path.read_text()}") from None
    if code != 0:  # a fault (e.g. an overloaded controller): reported as the run's result, and the bench goes on
        lines = err_path.read_text(errors="replace").strip().splitlines()
        print(f"bench: the {n}-robot run exited {code}: {lines[-1] if lines else ''}", file=sys.stderr)
    if STALL_DUMPS and dump_path.exists() and (dumps := dump_path.read_text().count("Timeout (")):
        print(f"bench: {dumps} stall dump(s) of the {n}-robot run in {dump_path}", file=sys.stderr)
    log = read_messages(log_path)
    lat, lat_put = latencies_ms(log, raw["fleet_id"], summary["robots"])
    diagnostics = list(log.topic(DIAGNOSTICS_TOPIC))
    compute = [m.decode().get("compute_s", math.nan) * 1e3 for m in diagnostics]
    tick_times = np.array([m.log_time_s for m in diagnostics])
    longest_d_ms = math.nan
    if sampler is not None:
        sampler.wait(60)
        # the loop's spells between its first and last tick (the log's fsync at close comes after)
        rep = sched_report(sched_path, (tick_times[0], tick_times[-1]) if tick_times.size else (math.inf, math.inf))
        longest_d_ms = 1e3 * rep["main_longest_d_s"]
        for spell in rep["spells"]:
            if spell["length_s"] >= 0.05:
                when = "during the ticks" if spell["in_window"] else "outside the ticks"
                print(f"bench: {spell['thread']} of the {n}-robot run uninterruptible for "
                      f"{1e3 * spell['length_s']:.0f} ms {when}: {spell['stack'] or '(no stack: not root)'}",
                      file=sys.stderr)
    if b is None:
        ctl_pct = agents_pct = math.nan
    else:
        wall = b[0] - a[0]
        ctl_pct, agents_pct = 100 * (b[1] - a[1]) / wall, 100 * (b[2] - a[2]) / wall
    return {
        "robots": n, "agents": len(agents), "ticks": summary["ticks"], "missed": summary["missed_ticks"],
        "lateness_p50_ms": 1e3 * summary["tick_lateness_s"]["p50"],
        "lateness_p99_ms": 1e3 * summary["tick_lateness_s"]["p99"],
        "lateness_max_ms": 1e3 * summary["tick_lateness_s"]["max"],
        # the loop's longest quiet spell: a stall shows here, not in the lateness of the ticks it skipped
        "longest_tick_gap_ms": 1e3 * float(np.diff(tick_times).max()) if tick_times.size > 1 else math.nan,
        "longest_d_spell_ms": longest_d_ms,  # --sched-sample: the loop's thread uninterruptible, during the ticks
        "tick_compute_p50_ms": pct(compute, 50), "tick_compute_p99_ms": pct(compute, 99),
        "latency_p50_ms": pct(lat, 50), "latency_p99_ms": pct(lat, 99), "latency_max_ms": max(lat, default=math.nan),
        "put_latency_p50_ms": pct(lat_put, 50), "put_latency_p99_ms": pct(lat_put, 99),
        "cpu_controller_pct": ctl_pct, "cpu_agents_pct": agents_pct,
        "cpu_per_robot_pct": (ctl_pct + agents_pct) / n,
        "summary_compute_p99_ms": 1e3 * (summary["control_compute_s"]["p99"] or math.nan),
        "summary_cpu_pct": 100 * (summary.get("cpu_s") or math.nan) / summary["duration_s"],
        "queue_dropped": summary.get("queue_dropped"),
        "fresh_share": _fresh_share(log, 2.0 / raw["rate_hz"]),
        "delivery_ratio": summary.get("delivery_ratio"),
        "worst_margin": summary.get("worst_margin"),
        "violations": [k for k, v in summary["violations"].items() if v],
        "stopped_by": summary.get("stopped_by"), "exit_code": code,
        "log_summary_equal": _log_summary_equal(log_path, summary),
        "log_mb": log_path.stat().st_size / 1e6,
    }


def _fresh_share(log, age_s: float) -> float:
    """The smallest share, over robots, of ticks at which the robot's newest state was at most
    ``age_s`` old (the diagnostics' ``state_ages``)."""
    ages = np.array([[math.inf if a is None else a for a in m.decode()["state_ages"]]
                     for m in log.topic(DIAGNOSTICS_TOPIC)], float)
    return float((ages <= age_s).mean(axis=0).min()) if ages.size else math.nan


def _log_summary_equal(log_path: Path, summary: dict) -> bool:
    out = subprocess.run([sys.executable, "-m", "fleet.cli.log", "summary", str(log_path)], capture_output=True,
                         text=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        return json.loads(out.stdout) == summary
    except json.JSONDecodeError:
        return False


# --------------------------------------------------------------------------- the law


def time_law(n: int, repeats: int) -> dict:
    t_parse = time.perf_counter()
    config = parse_config(raw_config(n, f"law{n}"))
    t_parse = time.perf_counter() - t_parse
    poses = config.initial_poses()
    t = 1.0
    v0, v0_dot = config.v0(t), config.v0_dot(t)
    law = config.control.law("fixed_time_ppc")
    baseline = config.control.law("distance_baseline")
    ctl = FormationController(config.control)
    core = ControllerCore(config.control)
    for k, r in enumerate(config.robots):
        state = wire.State(0, 0.0, poses[k, 0], poses[k, 1], poses[k, 2], 0.0, 0.0, -1, False)
        core.on_state(0.0, r.id, wire.encode_state(state))
    core.start(0.0)
    reps = max(5, repeats if n <= 1000 else repeats // 4)
    return {
        "robots": n, "edges": int(law.graph.n_edges),
        "incidence": "dense" if isinstance(law.graph._incidence, np.ndarray) else "sparse",
        "parse_s": t_parse,
        "law_ms": 1e3 * median_wall(lambda: law(t, poses, v0, v0_dot), reps),
        "compute_ms": 1e3 * median_wall(lambda: ctl.compute(t, poses), reps),
        "baseline_ms": 1e3 * median_wall(lambda: baseline(t, poses, v0, v0_dot), reps),
        "tick_ms": 1e3 * median_wall(lambda: core.encode(t, core.control(t)), max(5, reps // 4)),
    }


def time_compensation(n: int, duration: float) -> dict:
    """Controller compute per tick with and without the latency compensation, in virtual time
    (``run_virtual`` over the lossy link; the summary's ``control_compute_s``), and the process
    CPU of the whole run (the estimators' solves run between ticks, outside ``compute_s``)."""
    from fleet.run.virtual import run_virtual

    out: dict = {"robots": n, "duration_s": duration}
    for label, comp in (("plain", False), ("comp", True)):
        raw = raw_config(n, f"comp{n}", LOSSY, 1, comp) if n != 3 else _lab(comp)
        raw["duration_s"] = duration
        config = parse_config(raw)
        c0 = time.process_time()
        run = run_virtual(config, keep_trajectory=False)
        cpu = time.process_time() - c0
        cc = run.summary()["control_compute_s"]
        out[f"{label}_p50_ms"], out[f"{label}_p99_ms"] = 1e3 * cc["p50"], 1e3 * cc["p99"]
        out[f"{label}_cpu_s"] = cpu
    return out


def _lab(compensation: bool) -> dict:
    raw = yaml.safe_load((REPO / "configs" / "lab.yaml").read_text())
    raw["network"] = {**LOSSY, "seed": 1}
    if compensation:
        raw.setdefault("controller", {})["latency_compensation"] = {"enabled": True}
    return raw


# --------------------------------------------------------------------------- output


def print_compensation(rows: list[dict]) -> None:
    print("\nLatency compensation per tick in virtual time (100 +- 20 ms, 2 % loss; control_compute_s of the "
          "summary; CPU: the whole run, estimator solves included)")
    head = ("robots", "sim s", "plain p50", "plain p99", "plain CPU", "comp p50", "comp p99", "comp CPU")
    print("| " + " | ".join(head) + " |")
    print("|" + "---:|" * len(head))
    for r in rows:
        print(f"| {r['robots']} | {r['duration_s']:g} | {r['plain_p50_ms']:.2f} ms | {r['plain_p99_ms']:.2f} ms "
              f"| {r['plain_cpu_s']:.2f} s | {r['comp_p50_ms']:.2f} ms | {r['comp_p99_ms']:.2f} ms "
              f"| {r['comp_cpu_s']:.2f} s |")


def _ms(value: float) -> str:
    """A time in ms, ``-`` when not measured (NaN)."""
    return "-" if math.isnan(value) else f"{value:.0f} ms"


def print_runs(rows: list[dict], duration: float) -> None:
    print(f"\nReal-time runs, 10 Hz, {duration:g} s each (summary figures; CPU as % of one core)")
    head = ("robots", "law", "link", "seed", "busy", "ticks", "missed", "longest tick gap", "loop in D (longest, ticking)",
            "compute p99", "ctl CPU",
            "agents CPU", "fresh <= 2 periods", "queue dropped", "delivery", "worst margin", "violations",
            "stopped by", "log summary equal")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print(f"| {r['robots']} | {r['law']} | {r['link']} | {r['seed']} | {r['busy']} | {r['ticks']} "
              f"| {r['missed']} | {r['longest_tick_gap_ms']:.0f} ms | {_ms(r.get('longest_d_spell_ms', math.nan))} "
              f"| {r['summary_compute_p99_ms']:.2f} ms "
              f"| {r['summary_cpu_pct']:.0f} % "
              f"| {r['cpu_agents_pct']:.0f} % | {100 * r['fresh_share']:.1f} % | {r['queue_dropped']} "
              f"| {r['delivery_ratio']:.3f} | {r['worst_margin']:+.3f} | {', '.join(r['violations']) or 'none'} "
              f"| {_stopped(r)} | {'yes' if r['log_summary_equal'] else 'NO'} |")


def _stopped(row: dict) -> str:
    """Why a run stopped, with its exit code when it was a fault."""
    code = row.get("exit_code")
    return f"{row['stopped_by']} (exit {code})" if code else str(row["stopped_by"])


def median_rows(rows: list[dict]) -> dict:
    out = dict(rows[0])
    for key, value in rows[0].items():
        if isinstance(value, float):
            out[key] = statistics.median(r[key] for r in rows)
        elif isinstance(value, int) and not isinstance(value, bool) and key != "robots":
            out[key] = max(r[key] for r in rows)  # counts: the worst repeat
    return out


def print_realtime(rows: list[dict], duration: float, repeats: int, per_agent: int) -> None:
    print(f"\nReal time, 10 Hz, {duration:g} s per run, median of {repeats} run(s); "
          f"{per_agent} robots per agent process; perfect links")
    head = ("robots", "agents", "ticks", "missed", "late p50", "late p99", "late max", "tick cpu p99",
            "ctl->agent p50", "p99", "max", "put->agent p50", "p99", "CPU ctl", "CPU agents", "CPU/robot")
    print("| " + " | ".join(head) + " |")
    print("|" + "---:|" * len(head))
    for r in rows:
        print(f"| {r['robots']} | {r['agents']} | {r['ticks']} | {r['missed']} | {r['lateness_p50_ms']:.2f} ms "
              f"| {r['lateness_p99_ms']:.2f} ms | {r['lateness_max_ms']:.2f} ms | {r['tick_compute_p99_ms']:.2f} ms "
              f"| {r['latency_p50_ms']:.2f} ms | {r['latency_p99_ms']:.2f} ms | {r['latency_max_ms']:.1f} ms "
              f"| {r['put_latency_p50_ms']:.2f} ms | {r['put_latency_p99_ms']:.2f} ms "
              f"| {r['cpu_controller_pct']:.1f} % | {r['cpu_agents_pct']:.1f} % | {r['cpu_per_robot_pct']:.2f} % |")
    bad = [r["robots"] for r in rows if r["violations"]]
    if bad:
        print(f"(runs with constraint violations: {bad})")


def print_law(rows: list[dict]) -> None:
    print("\nControl law per tick in virtual time (median; triangulated_grid, 2n-3 edges)")
    head = ("robots", "edges", "incidence", "law", "ns/edge", "growth vs edges", "compute()", "baseline",
            "tick (control+encode)")
    print("| " + " | ".join(head) + " |")
    print("|" + "---:|" * len(head))
    prev = None
    for r in rows:
        growth = "" if prev is None else (f"{r['law_ms'] / prev['law_ms']:.1f}x time / "
                                          f"{r['edges'] / prev['edges']:.1f}x edges")
        print(f"| {r['robots']} | {r['edges']} | {r['incidence']} | {r['law_ms'] * 1e3:.0f} us "
              f"| {r['law_ms'] * 1e6 / r['edges']:.0f} | {growth} | {r['compute_ms'] * 1e3:.0f} us "
              f"| {r['baseline_ms'] * 1e3:.0f} us | {r['tick_ms']:.2f} ms |")
        prev = r


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", default="10,50,100", help="real-time fleet sizes")
    parser.add_argument("--duration", type=float, default=30.0, help="real-time run length [s] (>= 4)")
    parser.add_argument("--robots-per-agent", type=int, default=None,
                        help="default: 25 up to 100 robots, a quarter of the fleet above")
    parser.add_argument("--repeats", type=int, default=1, help="real-time runs per size")
    parser.add_argument("--law-robots", default="10,100,1000,10000")
    parser.add_argument("--law-repeats", type=int, default=200)
    parser.add_argument("--compensation-robots", default="3,100,1000",
                        help="fleet sizes for the compensation's compute per tick, virtual time ('' skips)")
    parser.add_argument("--compensation-duration", type=float, default=10.0, help="virtual run length [s]")
    parser.add_argument("--compensated", default="",
                        help="real-time sizes run with compensation over the lossy link, each beside the plain "
                             "law on the same link and seed (e.g. 100)")
    parser.add_argument("--seeds", default="1", help="link seeds of the --compensated runs")
    parser.add_argument("--busy", default="0", help="busy processes beside the --compensated runs (e.g. 0,2)")
    parser.add_argument("--skip-realtime", action="store_true")
    parser.add_argument("--skip-law", action="store_true")
    parser.add_argument("--keep", metavar="DIR", help="keep configs, logs and outputs in DIR")
    parser.add_argument("--json", metavar="FILE", help="write every number as JSON")
    parser.add_argument("--sched-sample", action="store_true",
                        help="sample the controller's threads from /proc every 5 ms (sched_sample.py; "
                             "<run>.sched.json beside its log) and report its loop's uninterruptible spells")
    parser.add_argument("--stall-dumps", action="store_true",
                        help=f"write the controller's thread stacks whenever its loop is quiet for {STALL_S:g} s "
                             "(<run>.stalls.txt beside its log; see stall_dump.py)")
    args = parser.parse_args(argv)
    global STALL_DUMPS, SCHED_SAMPLE
    STALL_DUMPS = args.stall_dumps
    SCHED_SAMPLE = args.sched_sample
    if args.duration < 4:
        parser.error("--duration must be at least 4 s (the CPU window skips the first and last second)")
    print(f"host: {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, Python "
          f"{platform.python_version()}, numpy {np.__version__}")
    results: dict = {}
    if not args.skip_law:
        law_rows = [time_law(int(n), args.law_repeats) for n in args.law_robots.split(",")]
        print_law(law_rows)
        results["law"] = law_rows
    if args.compensation_robots:
        comp_rows = [time_compensation(int(n), args.compensation_duration)
                     for n in args.compensation_robots.split(",")]
        print_compensation(comp_rows)
        results["compensation"] = comp_rows
    if not args.skip_realtime:
        with tempfile.TemporaryDirectory() as tmp:
            workdir = Path(args.keep) if args.keep else Path(tmp)
            workdir.mkdir(parents=True, exist_ok=True)
            rt_rows, rt_runs = [], []
            for n in filter(None, args.robots.split(",")):
                per_agent = agents_for(int(n), args.robots_per_agent)
                runs = [run_realtime(int(n), args.duration, per_agent, workdir) for _ in range(args.repeats)]
                rt_rows.append(median_rows(runs))
                rt_runs.extend(runs)
                print(f"  {n} robots: done", file=sys.stderr, flush=True)
            if rt_rows:
                print_realtime(rt_rows, args.duration, args.repeats, args.robots_per_agent or 25)
                print_runs(rt_runs, args.duration)  # each run: a criterion holds run by run, not in the median
                results["realtime"] = rt_rows
                results["realtime_runs"] = rt_runs
            runs = []
            for n in filter(None, args.compensated.split(",")):
                for busy in (int(b) for b in args.busy.split(",")):
                    for seed in (int(x) for x in args.seeds.split(",")):
                        for comp in (False, True):  # the plain law first: the baseline of the same run
                            runs.append(run_realtime(int(n), args.duration, agents_for(int(n), args.robots_per_agent),
                                                     workdir, LOSSY, seed, comp, busy))
                            print(f"  {n} robots, seed {seed}, busy {busy}, {runs[-1]['law']}: done",
                                  file=sys.stderr, flush=True)
            if runs:
                print_runs(runs, args.duration)
                results["compensated"] = runs
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
