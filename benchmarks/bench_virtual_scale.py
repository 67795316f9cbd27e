"""Benchmark virtual time at 100 robots: the 60 s grid100 sampled run of issue 13.

::

    python benchmarks/bench_virtual_scale.py [--cases plain,compensated,compensated-lossy]
        [--duration 60] [--repeats 5] [--baseline DIR]

Each case is one ``run_virtual`` of configs/grid100.yaml (100 robots, 25 per agent, 197 edges)
for ``--duration`` simulated seconds, in a fresh process, and its ``compute_s`` (the event
loop's wall time: the controller, the agents' firmware and link models, the summary digest):

- ``plain``: the paper's law on grid100's own perfect links;
- ``compensated``: ``controller.latency_compensation`` on, the same links;
- ``compensated-lossy``: compensation on, 100 +- 20 ms and 2 % loss both ways.

Issue 13 asks for at most 1.5 s (plain) and 6 s (compensated) for 60 s. ``--baseline DIR``:
another checkout (``git worktree add /tmp/old COMMIT``), run for run alternated with this one;
the machine's speed drifts (up to 2x on this VM), so the ratio of each pair is printed too.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from _timing import alternated, checkouts, run_in

REPO = Path(__file__).resolve().parents[1]
LIMITS_S = {"plain": 1.5, "compensated": 6.0, "compensated-lossy": 6.0}

#: The timed run, in a child process whose ``sys.path`` starts with the checkout under test.
_CHILD = r"""
import sys
sys.path.insert(0, sys.argv[1])
import yaml
from fleet.config import parse_config
from fleet.run.virtual import run_virtual
raw = yaml.safe_load(open(sys.argv[2]))
case, duration = sys.argv[3], float(sys.argv[4])
if case != "plain":
    raw["controller"]["latency_compensation"] = {"enabled": True}
if case == "compensated-lossy":
    link = {"delay_ms": 100, "jitter_ms": 20, "loss": 0.02}
    raw["network"] = {"downlink": dict(link), "uplink": dict(link)}
run = run_virtual(parse_config(raw), duration_s=duration, keep_trajectory=False)
print(run.compute_s)
"""


def time_once(root: Path, case: str, duration: float) -> float:
    return float(run_in(root, _CHILD, str(root / "configs" / "grid100.yaml"), case, repr(duration)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default="plain,compensated,compensated-lossy")
    parser.add_argument("--duration", type=float, default=60.0, help="simulated time per run [s]")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--baseline", help="another checkout, alternated with this one")
    args = parser.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    unknown = [c for c in cases if c not in LIMITS_S]
    if unknown:
        parser.error(f"--cases: unknown case {unknown[0]!r} (known: {', '.join(LIMITS_S)})")
    roots = checkouts(REPO, args.baseline)
    print(f"grid100 (100 robots), {args.duration:g} s simulated per run, compute_s, median of {args.repeats} "
          "(checkouts alternated run for run)")
    print("| case | code | median s | range s | x real time | limit | this / baseline, pairs |")
    print("|---|---|---:|---:|---:|---:|---|")
    for case in cases:
        walls = alternated(roots, lambda root, case=case: time_once(root, case, args.duration), args.repeats)
        ratios = ""
        if len(roots) == 2:
            mine, base = walls.values()
            pairs = [a / b for a, b in zip(mine, base)]
            ratios = f"median {statistics.median(pairs):.2f} ({min(pairs):.2f}-{max(pairs):.2f})"
        limit = LIMITS_S[case] * args.duration / 60.0
        for name, values in walls.items():
            median = statistics.median(values)
            print(f"| {case} | {name} | {median:.2f} | {min(values):.2f}-{max(values):.2f} | "
                  f"{args.duration / median:.0f} | {limit:g} s | {ratios if name == 'this checkout' else ''} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
