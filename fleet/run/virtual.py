"""Virtual time: the real-time control loop on a simulated clock and in-memory agents.

``fleet-sim --mode sampled``, ``fleet-stress`` and synthetic logs run exactly the code a
real-time run runs -- :class:`fleet.run.loop.ControlLoop` on a
:class:`~fleet.run.core.ControllerCore`, and one :class:`~robot_agent.core.AgentCore` per robot
(firmware model behind downlink and uplink models) exchanging the same msgpack payloads --
with two pieces swapped:

- :class:`VirtualClock`: ``now`` is simulated time; ``wait`` and ``sleep_until`` advance the
  simulation (the agents' own next events, and the deliveries in flight) instead of blocking.
  It wakes exactly, so its guard band is 0.
- :class:`SimFleet`: the transport. Commands reach an agent after ``transport_latency_s``
  (0 by default: the link model is the only delay); every agent output (state, truth, link
  batch) lands in the loop's sample queue at its own time, and each agent's liveliness token
  appears at its start time. The truths of one report instant, and the states published at
  one instant, land as one rows sample (:class:`~fleet.net.wire.TruthRows`,
  :class:`~fleet.net.wire.StateRows`): the loop and the summary digest take them as they are,
  any other sink gets each robot's own samples (:func:`fleet.net.samples.expand_rows`).

The run therefore follows the real-time protocol step by step (start rule, schedule, stop
rounds, events, diagnostics); only the controller's compute takes no virtual time. It is
measured instead (``control_compute_s`` of the summary), and a run whose p99 exceeds half a
period is flagged ``over_budget``: the real loop would not keep up with it.

The controller stamps its commands with :data:`VIRTUAL_CTL` (the agents latch to it as to a real
controller). A robot that does not follow is recorded -- events, flags, loop health -- but is
neither a fault nor cut from the law (``record``): a virtual run measures the law as it is.
"""

from __future__ import annotations

import heapq
import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fleet.config import FleetConfig
from fleet.errors import RuntimeFault
from fleet.log.digest import RunDigest
from fleet.log.layout import SUMMARY_ATTACHMENT
from fleet.log.recorder import McapRecorder
from fleet.log.runlog import McapRunLog, Tee
from fleet.log.summary import Trajectory
from fleet.net import wire
from fleet.net.samples import LocalQueue, Received, SampleQueue, streaming_gc
from fleet.run.core import ControllerCore
from fleet.run.loop import TAG_ALIVE, ControlLoop, LoopOutcome, LoopSettings, TickRecord
from fleet.run.protocol import RECORD, START_PHASE, Fault, tick_count
from robot_agent.core import AgentCore, build_core

__all__ = ["VirtualClock", "SimFleet", "VirtualRun", "run_virtual", "synthesize_log", "MODE_SAMPLED", "VIRTUAL_CTL"]

#: The summary's name for a virtual-time run.
MODE_SAMPLED = "sampled"
#: The controller id (``ctl``) of a virtual run's commands.
VIRTUAL_CTL = "virtual"
#: ``runtime.on_breach`` when the configuration leaves it unset: virtual time measures the damage
#: (``fleet-sim``, ``fleet-stress``); ``stop`` and ``hold`` run when the configuration asks.
DEFAULT_ON_BREACH = "continue"

_COMMANDS = 0
_ALIVE = 1


class SimFleet:
    """The agents of a virtual run and the in-memory transport to them (see the module docstring).

    Parameters
    ----------
    fleet_id : str
    agents : one :class:`AgentCore` for every robot (each starting at its own time).
    transport_latency_s : delay of every command between the controller and the agents [s].

    The commands of one tick reach the agents together (:meth:`end_burst`), as one batch through
    their downlinks: the same draws, per robot, as one command at a time.
    """

    def __init__(self, fleet_id: str, agents: AgentCore, transport_latency_s: float = 0.0) -> None:
        self.fleet_id = fleet_id
        self.agents = agents
        self.latency = float(transport_latency_s)
        self.samples = LocalQueue()
        self.clock: VirtualClock | None = None
        self._heap: list[tuple[float, int, int, Any]] = []
        self._order = 0
        self._burst: list[tuple[int, bytes, Any]] = []
        self._keys = {rid: {leaf: wire.robot_key(fleet_id, rid, leaf) for leaf in (wire.STATE, wire.TRUTH, wire.LINK)}
                      for rid in agents.robot_ids}
        for rid, start in zip(agents.robot_ids, agents.start_times.tolist()):
            self._push(start, _ALIVE, rid)

    def _push(self, t: float, kind: int, item: Any) -> None:
        heapq.heappush(self._heap, (t, self._order, kind, item))
        self._order += 1

    # ------------------------------------------------------------------ the transport

    def put_commands(self, commands, sent: list, now) -> None:
        t = now()  # (nothing here moves the virtual clock)
        self._burst.extend(commands)
        sent.extend([(robot_id, payload, t, command) for robot_id, payload, command in commands])

    def put_estop(self, payload: bytes) -> None:
        self.agents.on_estop(self.clock.now())

    def end_burst(self) -> None:
        burst, self._burst = self._burst, []
        if not burst:
            return
        now = self.clock.now()
        if self.latency > 0.0:
            self._push(now + self.latency, _COMMANDS, burst)
        else:
            self.agents.on_commands(now, burst)

    # ------------------------------------------------------------------ the world

    def run_until(self, deadline: float, samples: SampleQueue | None) -> None:
        """Process every event up to ``deadline`` [s] (inclusive); given a queue, return at the
        first instant after which samples wait in it (every event of that instant processed)."""
        heap, clock, agents = self._heap, self.clock, self.agents
        while True:
            te = agents.next_event_time()
            if heap and heap[0][0] < te:
                te = heap[0][0]
            if te > deadline:
                break
            if samples is not None and te > clock.t and len(samples):
                return
            if te > clock.t:
                clock.t = te
            while heap and heap[0][0] <= te:
                _, _, kind, item = heapq.heappop(heap)
                if kind == _COMMANDS:
                    agents.on_commands(te, item)
                else:
                    self.samples.put(Received(TAG_ALIVE, wire.alive_key(self.fleet_id, item), te, b""))
            self._deliver(agents.advance(te, encode=False))
        if not (samples is not None and len(samples)) and deadline > clock.t:
            clock.t = deadline

    def _deliver(self, outputs: list[tuple[int, str, bytes, Any]]) -> None:
        t = self.clock.t
        keys = self._keys
        put = self.samples.put
        for rid, kind, payload, message in outputs:  # the message travels decoded, in process
            put(Received(kind, keys[rid][kind] if rid is not None else "", t, payload, message))


class VirtualClock:
    """Simulated time for the control loop: waits advance ``world`` (a :class:`SimFleet`, or
    anything with ``run_until(deadline, samples)`` and a ``clock`` attribute)."""

    guard_s = 0.0
    prepare_s = 0.0  # a tick costs no virtual time: nothing to prepare ahead

    def __init__(self, world: SimFleet, t: float = 0.0) -> None:
        self.t = float(t)
        self.world = world
        world.clock = self

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.world.run_until(t, None)

    def wait(self, samples: SampleQueue, timeout: float) -> list[Received]:
        if not len(samples):
            self.world.run_until(self.t + max(timeout, 0.0), samples)
        return samples.drain()


@dataclass
class VirtualRun:
    """What a virtual-time run produced: how the loop ended, what it recorded (the digest, from
    which the summary comes) and the agents' own counters; ``compute_s`` is the wall time of
    the whole event loop [s]."""

    config: FleetConfig
    law: str
    outcome: LoopOutcome
    digest: RunDigest
    compute_s: float
    agent_counters: dict[int, dict[str, int]]

    @property
    def trajectory(self) -> Trajectory:
        """Ground truth at the report cycle over the run window, t = 0 at the first tick."""
        return self.digest.trajectory()

    @property
    def t0(self) -> float:
        return self.outcome.t0

    @property
    def ticks(self) -> int:
        return self.outcome.ticks

    @property
    def delivery_ratio(self) -> float | None:
        """Distinct commands the downlinks delivered over commands sent (:mod:`fleet.log.accounting`)."""
        return self.digest.delivery_ratio

    @property
    def saturated_fraction(self) -> float | None:
        return self.digest.saturated_fraction

    @property
    def delays_ms(self) -> dict[int, list[float]]:
        """Per robot, the whole-path delay of every delivered command [ms]."""
        return {rid: [1e3 * d for d in acc.path_delays.values] for rid, acc in self.digest.links.items()}

    def summary(self, mode: str = MODE_SAMPLED) -> dict:
        """``summary.json`` of the run (``compute_s`` is the event loop's wall time)."""
        summary = self.digest.summary(self.config.name, mode)
        summary["compute_s"] = self.compute_s
        return summary


def run_virtual(
    config: FleetConfig,
    law: str | None = None,
    duration_s: float | None = None,
    *,
    sink=None,
    on_tick: Callable[[TickRecord], None] | None = None,
    agent_start_s: Mapping[int, float] | None = None,
    start_delay_s: float | None = None,
    transport_latency_s: float = 0.0,
    t_start: float = 0.0,
    keep_trajectory: bool = True,
    fault_check: Callable[[], Fault | None] | None = None,
) -> VirtualRun:
    """Run the controller against emulated agents in virtual time.

    Parameters
    ----------
    config : validated configuration (robot model and network block included).
    law : law name (default: the configuration's).
    duration_s : run length after the controller's start (default: the configuration's).
    sink : another run sink beside the summary digest (e.g. a :class:`McapRunLog`).
    on_tick : called with every tick's :class:`~fleet.run.loop.TickRecord`.
    agent_start_s : per robot id, when its agent starts, relative to ``t_start`` [s] (default 0
        for every robot): the phase of its report cycle.
    start_delay_s : how long after holding a state from every robot the controller starts its
        schedule [s] (default: the start rule, ``START_PHASE`` of a period).
    transport_latency_s : delay of every command on its way to the agent [s].
    t_start : virtual time of the agents' start [s] (a synthetic log uses a wall-clock-like time).
    keep_trajectory : keep the aligned ground truth for :attr:`VirtualRun.trajectory` (False:
        the summary only, in memory that does not grow with the run).
    fault_check : asked by the loop after every tick and wait (:class:`~fleet.run.loop.ControlLoop`);
        a fault it returns stops and e-stops the fleet, as a log that cannot be written does in
        real time.

    Raises
    ------
    RuntimeFault
        Some robot sent no state within ``runtime.startup_timeout_s`` (virtual seconds), or
        ``fault_check`` reported a fault.
    """
    duration = config.duration_s if duration_s is None else float(duration_s)
    law_name = law or config.controller.law
    starts = dict(agent_start_s or {})
    agents = build_core(config, config.robot_ids,
                        [t_start + float(starts.get(rid, 0.0)) for rid in config.robot_ids])
    world = SimFleet(config.fleet_id, agents, transport_latency_s)
    clock = VirtualClock(world, t_start)
    digest = RunDigest(config.fleet_id, config.control, law_name, config.runtime.max_state_age_s,
                       keep_trajectory=keep_trajectory)
    settings = LoopSettings(
        rate_hz=config.rate_hz, n_ticks=tick_count(duration, config.rate_hz),
        startup_timeout_s=config.runtime.startup_timeout_s,
        start_delay_s=START_PHASE / config.rate_hz if start_delay_s is None else float(start_delay_s),
        on_agent_loss=config.runtime.on_agent_loss, max_state_age_s=config.runtime.max_state_age_s,
        on_breach=config.runtime.breach_policy(DEFAULT_ON_BREACH), stop_timeout_s=config.runtime.stop_timeout_s,
        on_not_following=RECORD)
    loop = ControlLoop(ControllerCore(config.control, law_name, VIRTUAL_CTL), settings, world, clock,
                       digest if sink is None else Tee(sink, digest),
                       [list(e) for e in config.formation.edges_ids], observers=[on_tick] if on_tick else (),
                       fault_check=fault_check)
    start = time.perf_counter()
    with streaming_gc():  # as the real-time loops: the run's short-lived rows, not the models, scanned
        outcome = loop.run()
    compute_s = time.perf_counter() - start
    if outcome.fault is not None:
        raise RuntimeFault(f"virtual run: {outcome.fault.message}")
    loop.sink.event(clock.now(), "counters", **loop.counters())
    return VirtualRun(config, law_name, outcome, digest, compute_s,
                      {rid: agents.counters(rid) for rid in config.robot_ids})


#: Zenoh transport latency of every command in a synthetic log [s].
TRANSPORT_S = 0.0004


def synthesize_log(
    path: str | os.PathLike[str],
    config: FleetConfig,
    duration_s: float | None = None,
    law: str | None = None,
    start: float = 1.7e9,
    with_summary: bool = True,
    chunk_size: int = 256 * 1024,
    mode: str = "realtime",
) -> Path:
    """Record a virtual-time run of ``config`` to ``path``, in the real-time log's layout.

    The run starts at ``start`` [s since the epoch], so the log looks like a real run; commands
    reach the agents :data:`TRANSPORT_S` after they are sent. Nothing sleeps or touches the
    network.

    Parameters
    ----------
    with_summary : attach ``summary.json`` at the end; False leaves it out, as for a killed
        controller.
    mode : the ``mode`` of the log's metadata (``realtime`` by default: the layout it mimics).
    """
    law_name = law or config.controller.law
    out = Path(path)
    meta = {"config_name": config.name, "mode": mode, "law": law_name, "fleet_id": config.fleet_id,
            "rate_hz": config.rate_hz, "synthetic": True}
    with McapRecorder(out, metadata=meta, config_text=config.source_text or None, chunk_size=chunk_size,
                      flush_interval_s=None) as rec:
        log = McapRunLog(rec, config.fleet_id, config.robot_ids)
        run = run_virtual(config, law_name, duration_s, sink=log, transport_latency_s=TRANSPORT_S, t_start=start,
                          keep_trajectory=False)
        if with_summary:
            summary = run.digest.summary(config.name, mode)  # as fleet-log computes it
            rec.add_attachment(SUMMARY_ATTACHMENT, json.dumps(summary, indent=2).encode(), "application/json",
                               run.outcome.t_end)
    return out
