"""Benchmark the controller's ingest: what handling one state, truth or link batch costs the loop.

::

    python benchmarks/bench_ingest.py [--robots 100,1000] [--seconds 3] [--repeats 5]

The samples are real traffic: a virtual-time run of a generated formation (``triangulated_grid``,
the agents in groups of 250 as ``--robots-per-agent 250`` starts them, a 20 +- 5 ms link) is
recorded, every state, truth and link batch encoded as on the wire. They are then handed, in
the real-time queue's slices (``ChannelQueue.batch``), to ``ControlLoop.handle_all`` of a loop
built as the real-time run builds it: the controller core, the MCAP log (to a temporary file)
and the summary digest. Nothing else runs: no Zenoh, no ticks, no agents.

Prints, per fleet size, the median over ``--repeats`` of the wall time per message (all kinds
together) and the share of one core the fleet's traffic takes at that cost (its messages per
second of virtual time times the cost of one).
"""

from __future__ import annotations

import argparse
import inspect
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_scale import raw_config  # noqa: E402

from fleet.config import parse_config  # noqa: E402
from fleet.log.digest import RunDigest  # noqa: E402
from fleet.log.recorder import McapRecorder  # noqa: E402
from fleet.log.runlog import McapRunLog, Tee  # noqa: E402
from fleet.net import wire  # noqa: E402
from fleet.net.samples import LocalQueue, Received, WallClock  # noqa: E402
from fleet.net.transport import ChannelQueue  # noqa: E402
from fleet.run.core import ControllerCore  # noqa: E402
from fleet.run.loop import ControlLoop, LoopSettings  # noqa: E402
from fleet.run.virtual import run_virtual  # noqa: E402

NETWORK = {"downlink": {"delay_ms": 20, "jitter_ms": 5, "loss": 0.0},
           "uplink": {"delay_ms": 20, "jitter_ms": 5, "loss": 0.0}}
GROUP = 250  # robots per agent process, as the 1,000-robot runs start them
#: the real-time queue's slice (ChannelQueue's default ``batch``)
_QUEUE_BATCH = inspect.signature(ChannelQueue).parameters["batch"].default


class _Recorder:
    """A run sink that keeps every state, truth and link batch the loop received, encoded."""

    def __init__(self) -> None:
        self.items: list[Received] = []

    def received(self, item: Received) -> None:
        kind = item.tag
        if kind in (wire.STATE, wire.TRUTH, wire.LINK):
            payload = item.payload or wire.encode_message(kind, item.message)
            self.items.append(Received(kind, item.key, item.t, payload))

    def __getattr__(self, name):
        return lambda *a, **k: None


class _Transport:
    def __init__(self) -> None:
        self.samples = LocalQueue()

    def put_commands(self, *a) -> None:
        pass

    def put_estop(self, *a) -> None:
        pass

    def end_burst(self) -> None:
        pass


def traffic(config, seconds: float) -> list[Received]:
    ids = config.robot_ids
    starts = {rid: 0.013 * (k // GROUP) for k, rid in enumerate(ids)}  # one report phase per agent
    rec = _Recorder()
    run_virtual(config, duration_s=seconds, sink=rec, agent_start_s=starts, keep_trajectory=False)
    return rec.items


def handle_cost(config, items: list[Received], workdir: Path) -> float:
    """Wall time [s] of handling ``items`` (in the real-time queue's slices) through a fresh loop."""
    core = ControllerCore(config.control, config.controller.law, "bench")
    digest = RunDigest(config.fleet_id, config.control, config.controller.law, config.runtime.max_state_age_s)
    settings = LoopSettings(rate_hz=config.rate_hz, n_ticks=10, startup_timeout_s=10.0, start_delay_s=0.05)
    with McapRecorder(workdir / "ingest.mcap", metadata={"mode": "bench"}) as recorder:
        log = McapRunLog(recorder, config.fleet_id, config.robot_ids)
        loop = ControlLoop(core, settings, _Transport(), WallClock(), Tee(log, digest),
                           [list(e) for e in config.formation.edges_ids])
        batch = _QUEUE_BATCH
        slices = [[Received(i.tag, i.key, i.t, i.payload) for i in items[k:k + batch]]
                  for k in range(0, len(items), batch)]
        start = time.perf_counter()
        for part in slices:
            loop.handle_all(part)
        return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", default="100,1000")
    parser.add_argument("--seconds", type=float, default=3.0, help="virtual seconds of traffic")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    print("| robots | messages | states / truths / links | us per message (median) | fleet's traffic, % of a core |")
    print("|---:|---:|---|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for n in [int(x) for x in args.robots.split(",") if x]:
            config = parse_config(raw_config(n, f"ingest{n}", NETWORK))
            items = traffic(config, args.seconds)
            kinds = [sum(1 for i in items if i.tag == k) for k in (wire.STATE, wire.TRUTH, wire.LINK)]
            walls = [handle_cost(config, items, Path(tmp)) for _ in range(args.repeats)]
            per = statistics.median(walls) / len(items)
            rate = len(items) / args.seconds
            print(f"| {n} | {len(items)} | {kinds[0]} / {kinds[1]} / {kinds[2]} | {per * 1e6:.2f} "
                  f"| {100 * per * rate:.1f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
