"""Where a process's threads wait, sampled from ``/proc`` (Linux): for the rare real-time stalls.

::

    python benchmarks/sched_sample.py PID OUT.json      # sample until PID exits
    python benchmarks/sched_sample.py --report OUT.json  # its uninterruptible spells

Every :data:`PERIOD_S` it reads, for each thread of PID, ``schedstat`` (CPU time, run-queue
wait) and its state, and when a thread is in uninterruptible sleep (``D``) its kernel stack
(``/proc/<pid>/task/<tid>/stack``: root only, else left out); the states and stacks of the
kernel's memory threads (kdamond, khugepaged, kcompactd, kswapd) too, while they run. The
stall it was written for: a controller's loop in ``D`` for 263 ms in ``brk`` while DAMON's
kdamond walked the process's pages (README, "Memory of a real-time process").
``bench_scale.py --sched-sample`` runs it beside every controller and reports each run's
longest ``D`` spell of the loop's thread.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time
from pathlib import Path

#: Between two looks [s]
PERIOD_S = 0.005
#: Spells shorter than this are not reported [s]
SPELL_MIN_S = 0.02
_KERNEL_THREADS = ("kdamond", "khugepaged", "kcompactd", "kswapd")


def _read(path: str) -> str | None:
    try:
        with open(path) as f:
            return f.read()
    except OSError:
        return None


def _state(stat: str) -> str:
    return stat.rsplit(") ", 1)[1][0]


def sample(pid: int, out: Path, period_s: float = PERIOD_S) -> None:
    """Sample ``pid``'s threads until it exits; write the samples to ``out`` (JSON)."""
    kernel = {}
    for entry in os.listdir("/proc"):
        comm = _read(f"/proc/{entry}/comm") if entry.isdigit() else None
        if comm and comm.strip().startswith(_KERNEL_THREADS):
            kernel[int(entry)] = comm.strip()
    names: dict[int, str] = {}
    rows: list[tuple[float, int, int, int, str]] = []  # t, tid, run ns, wait ns, state
    stacks: list[tuple[float, str, str]] = []  # t, thread name, kernel stack
    while os.path.exists(f"/proc/{pid}"):
        t = time.time()
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            break
        for entry in tids:
            base = f"/proc/{pid}/task/{entry}"
            sched, stat = _read(f"{base}/schedstat"), _read(f"{base}/stat")
            if sched is None or stat is None:
                continue
            tid = int(entry)
            if tid not in names:
                names[tid] = (_read(f"{base}/comm") or "?").strip()
            run, wait, _ = (int(x) for x in sched.split())
            state = _state(stat)
            rows.append((t, tid, run, wait, state))
            if state == "D" and (stack := _read(f"{base}/stack")):
                stacks.append((t, names[tid], stack))
        for kpid, name in kernel.items():
            stat = _read(f"/proc/{kpid}/stat")
            if stat and _state(stat) in "RD" and (stack := _read(f"/proc/{kpid}/stack")):
                stacks.append((t, name, stack))
        time.sleep(period_s)
    out.write_text(json.dumps({"pid": pid, "names": names, "rows": rows, "stacks": stacks}))


def _frames(stack: str, depth: int = 5) -> str:
    """The top ``depth`` function names of a kernel stack."""
    names = [line.split("] ", 1)[-1].split("+", 1)[0] for line in stack.strip().splitlines() if "] " in line]
    return " < ".join(names[:depth])


def report(path: Path, window: tuple[float, float] | None = None) -> dict:
    """The uninterruptible spells of at least :data:`SPELL_MIN_S` (per thread: start, length,
    the most common kernel stack in them, and whether it started inside ``window``, wall-clock
    seconds, None: everywhere) and the kernel threads' most common stacks, from a file
    :func:`sample` wrote. ``main_longest_d_s``: the longest spell of the process's first thread
    (a controller's loop) inside ``window`` (its ticks: the log's fsync at close is after them)."""
    data = json.loads(path.read_text())
    pid, names = data["pid"], {int(k): v for k, v in data["names"].items()}
    by_thread = collections.defaultdict(list)
    for t, tid, _run, _wait, state in data["rows"]:
        by_thread[tid].append((t, state))
    stacks = data["stacks"]
    spells = []
    for tid, seq in by_thread.items():
        start = None
        for t, state in [*seq, (seq[-1][0], "S")]:
            if state == "D" and start is None:
                start = t
            elif state != "D" and start is not None:
                if t - start >= SPELL_MIN_S:
                    inside = collections.Counter(_frames(s) for ts, name, s in stacks
                                                 if name == names[tid] and start <= ts <= t)
                    spells.append({"thread": names[tid], "tid": tid, "start": start, "length_s": t - start,
                                   "stack": inside.most_common(1)[0][0] if inside else "",
                                   "in_window": window is None or window[0] <= start <= window[1]})
                start = None
    kernel = collections.Counter(f"{name}: {_frames(s)}" for _, name, s in stacks if name.startswith(_KERNEL_THREADS))
    main = [s["length_s"] for s in spells if s["tid"] == pid and s["in_window"]]
    return {"spells": sorted(spells, key=lambda s: s["start"]), "main_longest_d_s": max(main, default=0.0),
            "kernel_threads": kernel.most_common(5)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pid", nargs="?", type=int)
    parser.add_argument("out", type=Path)
    parser.add_argument("--report", action="store_true", help="print the spells of a sampled file")
    args = parser.parse_args()
    if args.report:
        try:
            rep = report(args.out)
        except (OSError, ValueError, KeyError) as exc:  # missing, unreadable or not a sampled file
            parser.error(f"cannot read {args.out}: {exc}")
        for s in rep["spells"]:
            print(f"{s['thread']} (tid {s['tid']}): D for {1e3 * s['length_s']:.0f} ms at {s['start']:.3f}: {s['stack']}")
        for line, count in rep["kernel_threads"]:
            print(f"{count:6d} {line}")
        return 0
    if args.pid is None:
        parser.error("PID is required unless --report")
    sample(args.pid, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
