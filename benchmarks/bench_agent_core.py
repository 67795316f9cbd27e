"""Benchmark the agent's core in process: what a group of robots costs an agent, Zenoh aside.

::

    python benchmarks/bench_agent_core.py [--robots 250] [--seconds 10] [--repeats 5] [--baseline DIR]

One :class:`robot_agent.core.AgentCore` of ``--robots`` robots of a generated 1,000-robot
formation (``robot-agent --ids 1-250`` of ``bench_scale.py --robots 1000``), perfect links, is driven
as the agent process drives it, without the network: every 0.1 s one command per robot (random
velocities, seeded), encoded as on the wire, handed to ``on_commands`` in one call; ``advance``
every 10 ms with the payloads encoded. Each repeat times ``--seconds`` of simulated time in a fresh
process (the core's work grows with nothing but the run).

``--baseline DIR``: another checkout (e.g. ``git worktree add /tmp/old HEAD~3``) timed the same
way, alternated with this one, run for run. Prints the median over ``--repeats`` per checkout and
the share of one core that is.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from _timing import alternated, checkouts, run_in

REPO = Path(__file__).resolve().parents[1]

#: The timed run, in a child process whose ``sys.path`` starts with the checkout under test.
_CHILD = r"""
import sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
from fleet.config import parse_config
from fleet.net import wire
from robot_agent.core import build_core
robots, seconds = int(sys.argv[2]), float(sys.argv[3])
config = parse_config({"name": "agent-core", "fleet_id": "agent-core", "duration_s": 60.0, "rate_hz": 10.0,
                       "formation": {"generate": "triangulated_grid", "n": 1000, "spacing": 1.5},
                       "robot_model": "amigobot", "reference_velocity": ["0.1", "0.0"],
                       "controller": {"law": "fixed_time_ppc"}})
ids = list(config.robot_ids)[:robots]
core = build_core(config, ids, [0.0] * len(ids))
rng = np.random.default_rng(0)
seq = 0

def drive(span):
    global seq
    for k in range(int(round(span * 10))):
        t = 0.05 + 0.1 * seq
        seq += 1
        payloads = wire.encode_commands(np.full(len(ids), seq), t, rng.uniform(-0.3, 0.3, len(ids)),
                                        rng.uniform(-0.5, 0.5, len(ids)), "bench")
        core.on_commands(t, [(rid, p, None) for rid, p in zip(ids, payloads)])
        for sub in range(10):
            core.advance(t + 0.01 * (sub + 1), encode=True)

drive(2.0)  # warm-up: imports, caches, the report cycle under way
start = time.perf_counter()
drive(seconds)
print(time.perf_counter() - start)
"""


def time_once(root: Path, robots: int, seconds: float) -> float:
    return float(run_in(root, _CHILD, str(robots), repr(seconds)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=250)
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated time per repeat [s]")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--baseline", help="another checkout, alternated with this one")
    args = parser.parse_args(argv)
    walls = alternated(checkouts(REPO, args.baseline), lambda root: time_once(root, args.robots, args.seconds),
                       args.repeats)
    print(f"AgentCore, {args.robots} robots, perfect links, {args.seconds:g} s simulated per run, "
          f"median of {args.repeats} (checkouts alternated)")
    print("| code | median s | range s | share of one core |")
    print("|---|---:|---:|---:|")
    for name, values in walls.items():
        median = statistics.median(values)
        print(f"| {name} | {median:.3f} | {min(values):.3f}-{max(values):.3f} | {100 * median / args.seconds:.1f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
