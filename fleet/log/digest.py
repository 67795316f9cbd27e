"""What a run's summary is computed from, gathered once: live from the run loop, or from a log.

:class:`RunDigest` is a run sink (:class:`fleet.run.loop.RunSink`): the loop hands it every
command, received sample, tick and event as it goes (virtual-time runs, and the real-time run
beside its MCAP log). A log reader (:class:`fleet.log.reader.FleetLog`) feeds the same digest
from a recorded log, message by message, through its ``on_*`` methods. Both paths use only what
the log holds (payloads, event and diagnostics records, never MCAP's nanosecond times), so
``fleet-log summary`` of a log equals the summary the run computed live.

:meth:`RunDigest.summary` is ``summary.json`` (CONTRACTS.md section 4): the robots' ground truth
over the run window, aligned onto one grid as it arrives (:class:`fleet.log.summary.TruthAligner`)
and reduced block by block (:class:`fleet.log.summary.SummaryReducer`), and the run statistics
(:meth:`RunDigest.statistics`): ticks, lateness, controller compute per tick, link accounting
(:mod:`fleet.log.accounting`), loop health, events. The digest's memory does not grow with the
run's length (beyond two floats per tick), unless it is asked to keep the trajectory.
"""

from __future__ import annotations

import math
from array import array
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from fleet.control.formation import ControlSetup
from fleet.errors import WireError
from fleet.log.accounting import LinkAccount, fleet_delivery_ratio, fleet_uplink_delivery_ratio, percentiles, settle
from fleet.log.layout import stamp_of
from fleet.log.summary import SummaryReducer, Trajectory, TruthAligner, json_ready
from fleet.net import wire
from fleet.net.samples import Received
from fleet.run.protocol import DEFAULT_MAX_STATE_AGE_S, LoopHealth

__all__ = ["RunDigest", "EVENT_COUNTS"]

#: Events counted in the summary's ``events``.
EVENT_COUNTS = ("agent_lost", "agent_rejoined", "not_following", "barrier_breach", "angle_breach", "breach_response",
                "fault")
#: Ticks between two reductions of the ground truth (a second at 10 Hz: the per-robot work of
#: aligning is paid once a second, not every tick) ...
REDUCE_EVERY_TICKS = 10
#: ... or fewer, so that a reduction takes in at most about this many robot reports: at 1,000
#: robots a second's reduction was one lump of 50-85 ms inside every tenth tick of a real-time run,
#: while no sample was drained -- states 100-180 ms old by then, their robots stale at the next
#: tick. The summary does not depend on where the reductions fall.
REDUCE_ROWS = 1000


def reduce_every(robots: int) -> int:
    """Ticks between two reductions of the ground truth of a fleet of ``robots``."""
    return max(1, min(REDUCE_EVERY_TICKS, REDUCE_ROWS // max(int(robots), 1)))


class RunDigest:
    """The run's records, reduced as they come (see the module docstring).

    Parameters
    ----------
    fleet_id : str
    setup : the run's control setup (robots in config order, formation, law parameters).
    law : the law that runs (its barrier terms enter the angle errors).
    max_state_age_s : a robot whose state is older than this at a tick is stale there
        (``runtime.max_state_age_s``; :class:`fleet.run.protocol.LoopHealth`).
    keep_trajectory : also keep the aligned ground truth (:meth:`trajectory`, for figures).
    keep_series : the link accounts keep their timelines (:class:`LinkAccount`).
    links : link accounts to use (and add the run's robots to): a log reader feeds them once
        for its own statistics and the digest's.
    ground_truth : align and reduce the ground truth (False: the run statistics only, for a
        reader that shows no summary -- ``fleet-log info`` -- and :meth:`summary` raises).
    """

    def __init__(self, fleet_id: str, setup: ControlSetup, law: str,
                 max_state_age_s: float = DEFAULT_MAX_STATE_AGE_S, keep_trajectory: bool = False,
                 keep_series: bool = False, links: dict[int, LinkAccount] | None = None,
                 ground_truth: bool = True) -> None:
        self.fleet_id = fleet_id
        self.setup = setup
        self.law = law
        self.robot_ids = tuple(setup.robot_ids)
        self._index = {rid: k for k, rid in enumerate(self.robot_ids)}
        #: topic -> (robot id, leaf) of every robot topic this digest takes (a dict lookup per sample)
        self._topics = {wire.robot_key(fleet_id, rid, leaf): (rid, leaf) for rid in self.robot_ids
                        for leaf in (wire.STATE, wire.TRUTH, wire.LINK)}
        self.max_state_age_s = float(max_state_age_s)
        shared = links if links is not None else {}
        for rid in self.robot_ids:
            if rid not in shared:
                shared[rid] = LinkAccount(rid, keep_series)
        #: the run's robots' link accounts (shared with a log reader that feeds them itself)
        self.links = {rid: shared[rid] for rid in self.robot_ids}
        self.ground_truth = bool(ground_truth)
        self.aligner = TruthAligner(self.robot_ids)
        # only a digest that takes the ground truth reduces it (nor builds the eigensolver for it)
        self.reducer = SummaryReducer(setup, law) if self.ground_truth else None
        self.keep_trajectory = bool(keep_trajectory)
        self._blocks: list[tuple[np.ndarray, np.ndarray]] = []
        # state stamps: counted once they are behind the last tick (in the run window or not)
        self.states_received = np.zeros(len(self.robot_ids), np.int64)
        self._states_in_run = np.zeros(len(self.robot_ids), np.int64)
        self._pending_rows: array = array("q")
        self._pending_stamps: array = array("d")
        #: events by name: how many, the first and the last of each (not the whole list: a long
        #: run of breaches would grow it without bound)
        self.event_counts: Counter[str] = Counter()
        self._first_event: dict[str, dict[str, Any]] = {}
        self._last_event: dict[str, dict[str, Any]] = {}
        self._last_stop: dict[str, Any] | None = None  # the last stop event with a t_end
        self._breach_robots: set[int] = set()  # robots stopped or held by runtime.on_breach
        self._start: dict[str, Any] | None = None
        self.estops = 0
        self.undecodable = 0
        # per tick
        self.ticks = 0
        self.missed = 0
        self.last_k: int | None = None  # schedule index of the last tick
        self.lateness: array = array("d")
        self.compute: array = array("d")
        self.saturated = 0
        self.commands_in_ticks = 0
        self.health: LoopHealth | None = None
        self._not_following: Counter[int] = Counter()  # not_following events per robot

    # ------------------------------------------------------------------ the sink interface

    def commands(self, stamp: float, sent) -> None:
        """A tick's commands as sent (:meth:`fleet.run.loop.RunSink.commands`)."""
        links = self.links
        for robot_id, payload, _, command in sent:
            if command is None:
                try:
                    command = wire.decode_command(payload)
                except WireError:
                    self.undecodable += 1
                    continue
            account = links.get(robot_id)
            if account is not None:
                account.on_command(command.seq, command.stamp)

    def received(self, item: Received) -> None:
        self.received_many([item])

    #: it takes in-process rows as they are (:class:`~fleet.net.wire.TruthRows`: its columns to the
    #: aligner; :class:`~fleet.net.wire.StateRows`)
    takes_rows = True

    def received_many(self, items: list[Received]) -> None:
        """:meth:`received` of each sample, in order."""
        topics = self._topics
        state, truth, link, truth_rows, state_rows = wire.STATE, wire.TRUTH, wire.LINK, wire.TRUTHS, wire.STATES
        on_state, on_link = self.on_state, self.on_link
        t_rid, t_stamp, t_x, t_y, t_theta = truths = ([], [], [], [], [])  # ground truth taken in at once
        for item in items:
            where = topics.get(item.key)
            if where is None:
                if item.tag == truth_rows:
                    if t_rid:  # the truths before it first: the aligner takes each robot's in order
                        self.on_truths(*truths)
                        t_rid, t_stamp, t_x, t_y, t_theta = truths = ([], [], [], [], [])
                    rows = item.message
                    self.on_truths(rows.robot_ids, np.full(len(rows), rows.stamp), rows.x, rows.y, rows.theta)
                elif item.tag == state_rows:
                    self.on_states(item.message.robot_ids, [st.stamp for st in item.message.states])
                continue
            rid, leaf = where
            message = item.message
            try:
                if leaf == state:  # only its stamp counts here (the controller validated the state)
                    on_state(rid, message.stamp if message is not None else stamp_of(item.payload, math.nan))
                elif leaf == truth:
                    tr = message if message is not None else wire.decode_truth(item.payload)
                    t_rid.append(rid)
                    t_stamp.append(tr.stamp)
                    t_x.append(tr.x)
                    t_y.append(tr.y)
                    t_theta.append(tr.theta)
                elif leaf == link:
                    if message is not None:  # in process: the agent's rows (or a map)
                        on_link(rid, message)
                    else:
                        account = self.links.get(rid)
                        rows = wire.link_event_rows(item.payload)
                        if account is not None:
                            account.on_event_rows(rows)
            except WireError:
                self.undecodable += 1
        if t_rid:
            self.on_truths(*truths)

    # the records, decoded (a log reader decodes each payload once and hands it here)
    def on_command(self, robot_id: int, seq: int, stamp: float) -> None:
        account = self.links.get(robot_id)
        if account is not None:
            account.on_command(seq, stamp)

    def on_state(self, robot_id: int, stamp: float) -> None:
        k = self._index.get(robot_id)
        if k is None:
            return
        if stamp == stamp:
            self._pending_rows.append(k)
            self._pending_stamps.append(stamp)
        else:
            self.undecodable += 1

    def on_states(self, robot_ids: Sequence[int], stamps: list[float]) -> None:
        """:meth:`on_state` of each, in order (a fleet's reports of one instant)."""
        rows = list(map(self._index.get, robot_ids))
        if None in rows or any(stamp != stamp for stamp in stamps):  # someone else's robot, or no stamp
            for rid, stamp in zip(robot_ids, stamps):
                self.on_state(rid, stamp)
            return
        self._pending_rows.extend(rows)
        self._pending_stamps.extend(stamps)

    def on_truths(self, robot_ids: Sequence[int], stamps: Sequence[float], xs: Sequence[float],
                  ys: Sequence[float], thetas: Sequence[float]) -> None:
        """Ground-truth reports, in order (:meth:`fleet.log.summary.TruthAligner.add_many`)."""
        if self.ground_truth:
            self.aligner.add_many(robot_ids, stamps, xs, ys, thetas)

    def on_link(self, robot_id: int, batch: Any) -> None:
        """A link batch held in process (:func:`fleet.net.wire.link_rows_of`)."""
        account = self.links.get(robot_id)
        if account is not None:
            rows = wire.link_rows_of(batch)
            if rows:
                account.on_event_rows(rows)

    def estop(self, payload: bytes, t: float) -> None:
        self.estops += 1

    def tick(self, record) -> None:
        """A tick of the loop (:class:`fleet.run.loop.TickRecord`)."""
        foreign = None
        if record.foreign_ctl:
            foreign = np.array([rid in record.foreign_ctl for rid in self.robot_ids])
        self._tick(record.k, record.lateness_s, record.missed, record.compute_s,
                   int(np.count_nonzero(record.out.saturated)), len(record.out.saturated), record.state_ages, foreign)

    def event(self, t: float, name: str, **fields: Any) -> None:
        self.on_event(json_ready({"t": t, "event": name, **fields}))

    def flush_point(self) -> None:
        pass

    # ------------------------------------------------------------------ from a log

    def on_diagnostics(self, record: Mapping[str, Any]) -> None:
        """One ``/controller/diagnostics`` record as logged."""
        saturated = record.get("saturated") or []
        ages = record.get("state_ages") or []
        k = record.get("tick")
        others = record.get("foreign_ctl")
        foreign = None
        if isinstance(others, Mapping) and others:
            foreign = np.array([str(rid) in others for rid in self.robot_ids])
        self._tick(k if isinstance(k, int) and not isinstance(k, bool) else None,
                   float(record.get("lateness_s") or 0.0), int(record.get("missed") or 0),
                   record.get("compute_s"), _count_true(saturated), len(saturated), _ages(ages, len(self.robot_ids)),
                   foreign)

    def on_event(self, event: Mapping[str, Any]) -> None:
        """One ``/controller/events`` record as logged."""
        event = dict(event)
        name = event.get("event")
        if not isinstance(name, str):
            return
        self.event_counts[name] += 1
        if name == "not_following" and isinstance(event.get("robot"), int):
            self._not_following[event["robot"]] += 1
        self._first_event.setdefault(name, event)
        self._last_event[name] = event
        if name == "start" and self._start is None and _number(event.get("t0")):
            self._start = event
            self.aligner.start(float(event["t0"]))
        elif name == "breach_response":
            self._breach_robots.update(r for r in event.get("robots") or () if isinstance(r, int))
        elif name == "stop" and event.get("t_end") is not None:
            self._last_stop = event
            if self._start is not None and _number(event.get("t_end")):
                self.aligner.end(float(event["t_end"]))

    # ------------------------------------------------------------------ internals

    def _tick(self, k: int | None, lateness: float, missed: int, compute: float | None, saturated: int,
              robots: int, state_ages: np.ndarray | None, foreign: np.ndarray | None = None) -> None:
        self.ticks += 1
        self.missed = max(self.missed, missed)
        self.lateness.append(lateness)
        if compute is not None:
            self.compute.append(float(compute))
        self.saturated += saturated
        self.commands_in_ticks += robots
        if k is not None:
            self.last_k = k if self.last_k is None else max(self.last_k, k)
        if state_ages is not None:
            if self.health is None:
                start = self._start or {}
                self.health = LoopHealth(self.robot_ids, self.max_state_age_s, 1.0 / float(start.get("rate_hz") or 10.0))
            self.health.update(state_ages, foreign)
        if self.ticks % reduce_every(robots) == 0:
            self._reduce()

    def _reduce(self, final: bool = False) -> None:
        """Hand the aligned ground truth to the reducer and count the state stamps, up to the
        last tick (everything, at the end): neither depends on where the blocks fall."""
        if self._start is None:
            return
        horizon = self._horizon()
        if horizon is None and not final:
            return
        if self.ground_truth:
            blocks = self.aligner.finish() if final else self.aligner.ready(horizon)
            for t, poses in blocks:
                self.reducer.add(t, poses)
                if self.keep_trajectory:
                    self._blocks.append((t, poses))
        self._count_states(None if final else horizon)

    def _rate(self) -> float:
        return float((self._start or {}).get("rate_hz") or 10.0)

    def _horizon(self) -> float | None:
        """The scheduled time of the last tick [s]: the run window ends after it."""
        if self._start is None or self.last_k is None:
            return None
        return float(self._start["t0"]) + self.last_k / self._rate()

    def _count_states(self, horizon: float | None) -> None:
        if not self._pending_stamps:
            return
        rows = np.frombuffer(self._pending_rows, np.int64)
        stamps = np.frombuffer(self._pending_stamps, float)
        n = len(self.robot_ids)
        if horizon is None:
            done = np.ones(stamps.size, bool)
        else:
            done = stamps <= horizon  # stamps after the last tick may still be after t_end
        t0, t_end = self.window()
        self.states_received += np.bincount(rows[done], minlength=n)
        in_run = done & (stamps >= t0) & (stamps <= t_end)
        self._states_in_run += np.bincount(rows[in_run], minlength=n)
        keep = ~done
        self._pending_rows = array("q", rows[keep].tolist())
        self._pending_stamps = array("d", stamps[keep].tolist())

    def _event(self, name: str, last: bool = False) -> dict[str, Any] | None:
        if name == "start" and not last:
            return self._start
        return (self._last_event if last else self._first_event).get(name)

    # ------------------------------------------------------------------ results

    @property
    def started(self) -> bool:
        return self._event("start") is not None

    def window(self) -> tuple[float, float]:
        """``(t0, t_end)`` of the run [s]: the ``start`` event's t0 and the ``stop`` event's
        t_end; for a run cut short (no stop event), the end of the last tick's period (its
        schedule index + 1 periods after t0; the tick count, for records without one).

        Raises
        ------
        ValueError
            No run recorded (no ``start`` event).
        """
        start = self._event("start")
        if start is None:
            raise ValueError("no run recorded (no 'start' event)")
        t0 = float(start["t0"])
        stop = self._last_stop
        if stop is not None:
            return t0, float(stop["t_end"])
        ticks = self.ticks if self.last_k is None else self.last_k + 1
        return t0, t0 + ticks / self._rate()

    def finish(self) -> None:
        """Reduce what is left (the end of the run window); idempotent. Called by
        :meth:`summary`, :meth:`statistics` and :meth:`trajectory`.

        Raises
        ------
        ValueError
            No run recorded, or some robot has no ground truth.
        """
        self.window()
        if self.aligner.t_end is None:  # a run cut short: its window ends one period after the last tick
            self.aligner.end(self.window()[1])
        self._reduce(final=True)

    def trajectory(self) -> Trajectory:
        """The aligned ground truth over the run window, t = 0 at t0 (``keep_trajectory`` only)."""
        if not self.keep_trajectory:
            raise ValueError("this digest did not keep the trajectory (keep_trajectory=False)")
        self.finish()
        if not self._blocks:
            raise ValueError("no ground truth in the run window")
        return Trajectory(np.concatenate([b[0] for b in self._blocks]), np.concatenate([b[1] for b in self._blocks]))

    @property
    def delivery_ratio(self) -> float | None:
        settle(self.links.values())
        return fleet_delivery_ratio(self.links.values())

    @property
    def saturated_fraction(self) -> float | None:
        return self.saturated / self.commands_in_ticks if self.commands_in_ticks else None

    def control_compute(self) -> dict[str, float | None]:
        """``control_compute_s``: p50, p99 and max of the controller's compute per tick [s]."""
        return percentiles(self.compute)

    def statistics(self) -> dict[str, Any]:
        """The run statistics of the summary (every sampled mode): see the module docstring."""
        t0, t_end = self.window()
        self._count_states(None)
        settle(self.links.values())
        start = self._event("start") or {}
        stop = self._event("stop", last=True) or {}
        counted = self._event("counters", last=True) or {}
        counted_robots = counted.get("robots") or {}
        rate = float(start.get("rate_hz") or 10.0)
        link: dict[str, dict[str, Any]] = {}
        for rid, acc in self.links.items():
            mine = counted_robots.get(str(rid), {})
            k = self._index[rid]
            link[str(rid)] = {
                "commands_sent": acc.commands_logged,
                "commands_published": mine.get("commands_published"),
                "states_rejected": mine.get("states_rejected"),
                "states_stale": mine.get("states_stale"),
                "states_received": int(self.states_received[k]),
                "states_in_run": int(self._states_in_run[k]),
                "link_events": dict(acc.kinds),
                "downlink_delivery_ratio": acc.delivery_ratio,
                "uplink_delivery_ratio": acc.uplink_delivery_ratio,
            }
        compute = self.control_compute()
        names = self.event_counts
        published = counted.get("commands_published")
        logged = sum(acc.commands_logged for acc in self.links.values())
        return {
            "t0": t0,
            "t_end": t_end,
            "rate_hz": rate,
            "stopped_by": stop.get("reason"),
            "ticks": self.ticks,
            "missed_ticks": self.missed,
            "tick_lateness_s": percentiles(self.lateness),
            "control_compute_s": compute,
            "over_budget": bool(compute["p99"] is not None and compute["p99"] > 0.5 / rate),
            "cpu_s": stop.get("cpu_s"),
            "link": link,
            "delivery_ratio": self.delivery_ratio,
            "uplink_delivery_ratio": fleet_uplink_delivery_ratio(self.links.values()),
            "saturated_fraction": self.saturated_fraction,
            "loop_health": self.health.summary(self._not_following) if self.health is not None else None,
            "commands_published": published,
            "commands_logged": logged,
            "commands_unlogged": published - logged if isinstance(published, int) else None,
            "log_fault": None,
            "log_backlog_max_bytes": counted.get("log_backlog_max_bytes"),
            "on_breach": start.get("on_breach"),
            "breach_response": self._breach_response(),
            **self._stop_confirmation(),
            "states_rejected": counted.get("states_rejected"),
            "unrecorded_samples": counted.get("unrecorded"),
            "queue_dropped": counted.get("queue_dropped"),
            "events": {name: names.get(name, 0) for name in EVENT_COUNTS},
        }

    def _breach_response(self) -> dict[str, Any] | None:
        """What ``runtime.on_breach`` did: None when it did nothing (no breach, or ``continue``)."""
        first = self._event("breach_response")
        if first is None:
            return None
        return {"policy": first.get("policy"), "first_breach_tick": first.get("tick"),
                "first_breach_t_run": first.get("t_run"), "t": first.get("t"),
                "robots_stopped": sorted(self._breach_robots),
                "responses": self.event_counts.get("breach_response", 0)}

    def _stop_confirmation(self) -> dict[str, Any]:
        """``stops_confirmed`` (null without the event: a log cut short), ``unconfirmed_robots``
        and ``stop_confirm_s`` (first stop round to the last robot's confirmation [s])."""
        ev = self._event("stops_confirmed", last=True)
        if ev is None:
            return {"stops_confirmed": None, "unconfirmed_robots": None, "stop_confirm_s": None}
        return {"stops_confirmed": bool(ev.get("confirmed")), "unconfirmed_robots": list(ev.get("unconfirmed") or []),
                "stop_confirm_s": ev.get("wait_s")}

    def summary(self, name: str, mode: str) -> dict[str, Any]:
        """``summary.json`` of the run (CONTRACTS.md section 4).

        Raises
        ------
        ValueError
            No run recorded, or no ground truth of some robot in it.
        """
        if not self.ground_truth:
            raise ValueError("this digest did not take the ground truth (ground_truth=False)")
        t0, t_end = self.window()
        self.finish()
        if self.reducer.samples == 0:
            raise ValueError("no ground truth in the run window")
        stop = self._event("stop", last=True) or {}
        compute_s = float(stop.get("loop_s") or (t_end - t0))
        return json_ready(self.reducer.result(name, mode, compute_s, self.statistics()))


def _count_true(flags: list) -> int:
    """How many entries of a logged flag list are true."""
    return sum(map(bool, flags))


def _ages(ages: list, n: int) -> np.ndarray | None:
    """A logged ``state_ages`` list (null: no state yet) as floats, NaN for null; None when it is
    not one number per robot."""
    if len(ages) != n:
        return None
    try:
        return np.array(ages, float)  # None -> NaN
    except (TypeError, ValueError):
        return np.array([a if isinstance(a, (int, float)) and not isinstance(a, bool) else np.nan for a in ages],
                        float)


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
