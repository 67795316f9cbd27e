"""What every benchmark here times with: the median wall time of repeated calls, and the load."""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path


def median_wall(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time [s] of ``repeats`` calls of ``fn``, after one warm-up call."""
    fn()  # warm-up (imports, caches)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, as text (other work skews a benchmark)."""
    a, b, c = os.getloadavg()
    return f"{a:.2f} {b:.2f} {c:.2f}"


def interleaved_walls(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    """Wall times [s] of ``repeats`` calls of each of ``fns``, taken in turns (A, B, A, B, ...) after
    one warm-up call of each, so a change of load on a shared machine hits every case alike."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return times


def checkouts(repo: Path, baseline: str | None) -> dict[str, Path]:
    """The checkouts a benchmark times, by the name it prints: this one, and ``baseline`` (another
    checkout, e.g. ``git worktree add /tmp/old COMMIT``) when given."""
    roots = {"this checkout": repo}
    if baseline:
        roots["baseline " + Path(baseline).name] = Path(baseline).resolve()
    return roots


def run_in(root: Path, code: str, *args: str) -> str:
    """The last line ``code`` prints, run with ``python -c`` in a fresh process whose imports come
    from checkout ``root`` (``sys.argv[1]`` is ``root``, then ``args``)."""
    out = subprocess.run([sys.executable, "-c", code, str(root), *args], capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONPATH": str(root)})
    return out.stdout.strip().splitlines()[-1]


def alternated(roots: dict[str, Path], measure: Callable[[Path], float], repeats: int) -> dict[str, list[float]]:
    """``repeats`` measures of every checkout of ``roots``, run for run in turns, so a drift of the
    machine's speed hits every checkout alike."""
    values: dict[str, list[float]] = {name: [] for name in roots}
    for _ in range(repeats):
        for name, root in roots.items():
            values[name].append(measure(root))
    return values
