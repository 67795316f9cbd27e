"""Link accounting, once, for every reader of a run: the summary (live or from a log), the run
statistics, ``fleet-stress`` rows and ``fleet-log info``.

One definition of delivery
--------------------------
A robot's **downlink delivery ratio** is the number of *distinct* command sequence numbers the
emulated link delivered (a ``delayed`` event: lost ones get ``dropped``) over the number of
distinct commands the controller sent. A duplicated command counts once, so the ratio never
exceeds 1; a command lost between the controller and the agent (never seen by the link model)
counts as not delivered, and a delivery of a sequence number the controller did not send (another
controller's command, counted ``foreign`` by the agent) counts for nothing. The **uplink delivery
ratio** is the distinct state reports the uplink delivered (``state_delayed``) over those the
firmware produced (``state_delayed`` or ``state_dropped``). The fleet's ratio sums numerators and denominators over robots.

Sequence numbers are kept as flags in a ``bytearray`` indexed by seq: one byte per command,
whatever the run's length, instead of Python sets.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from fleet.net.wire import LINK_BATCH_PERIOD_S, LinkEventRow, event_rows

__all__ = ["Quantiles", "LinkAccount", "LINK_SETTLE_S", "settle", "fleet_delivery_ratio",
           "fleet_uplink_delivery_ratio", "percentiles", "distribution"]

_SENT = 1
_DELAYED = 2  # the link model delivers it (at least one copy)
_DROPPED = 4
_DELIVERED = 8  # a copy reached the firmware
_STATE_OK = 1
_STATE_LOST = 2


def _mark(flags: bytearray, seq: int, bit: int) -> int:
    """Set ``bit`` of ``flags[seq]`` (growing the array); the flags it had before (-1 for a
    negative seq, which is not marked)."""
    if seq < 0:
        return -1
    if seq >= len(flags):
        flags.extend(bytes(max(seq + 1 - len(flags), len(flags) + 1024)))
    old = flags[seq]
    flags[seq] = old | bit
    return old


class Quantiles:
    """A distribution kept for its percentiles in bounded memory.

    Every value up to :attr:`CAP` (exact percentiles), then a systematic sample: when the
    buffer fills, every second value is kept and the stride doubles, so the buffer holds between
    CAP/2 and CAP values evenly spread over the whole run. The count and the maximum stay exact.
    Deterministic (no random sampling), so a run's digest and its log's agree. Values are held as
    C doubles (8 bytes each): 16 KiB per distribution at most.
    """

    CAP = 2048
    #: Values taken in before they are sampled into the buffer: an add is an append (a log's
    #: reader adds a million values), the sampling done a run at a time. Reading flushes them.
    PENDING = 128

    __slots__ = ("_buf", "_n", "_max", "_last", "_stride", "_pending")

    def __init__(self) -> None:
        self._buf = array("d")
        self._n = 0
        self._max = -math.inf
        self._last: float | None = None
        self._stride = 1
        self._pending = array("d")

    def add(self, x: float) -> None:
        pending = self._pending
        pending.append(x)
        if len(pending) >= self.PENDING:
            self._flush()

    def extend(self, xs: Iterable[float]) -> None:
        """:meth:`add` of every value, in order."""
        pending = self._pending
        pending.extend(xs)
        if len(pending) >= self.PENDING:
            self._flush()

    @property
    def n(self) -> int:
        """How many values were added."""
        if self._pending:
            self._flush()
        return self._n

    @property
    def max(self) -> float:
        """The largest value added (-inf before the first; a NaN is never the largest)."""
        if self._pending:
            self._flush()
        return self._max

    @property
    def last(self) -> float | None:
        """The latest value (a live view shows it); None before the first."""
        if self._pending:
            self._flush()
        return self._last

    def _flush(self) -> None:
        """The pending values into the buffer, as one add each would have kept them, by slices:
        the values kept between two halvings of the buffer are every stride-th one."""
        xs, self._pending = self._pending, array("d")
        size = len(xs)
        if not size:
            return
        self._last = xs[-1]
        top = max(xs)
        if top != top:  # a NaN never becomes the maximum (nor does max() skip it)
            top = max((x for x in xs if x == x), default=-math.inf)
        if top > self._max:
            self._max = top
        i = 0
        while i < size:
            stride, buf = self._stride, self._buf
            first = i + (-self._n) % stride  # the next value kept: the one whose count is a multiple of stride
            room = self.CAP - len(buf)
            fill = first + (room - 1) * stride  # the value that fills the buffer
            if fill >= size:
                buf.extend(xs[first:size:stride])
                self._n += size - i
                return
            buf.extend(xs[first:fill + 1:stride])
            self._n += fill + 1 - i
            self._buf = buf[::2]
            self._stride = stride * 2
            i = fill + 1

    @property
    def values(self) -> np.ndarray:
        """The values kept (all of them up to CAP), in arrival order."""
        if self._pending:
            self._flush()
        return np.frombuffer(self._buf, float).copy()

    @property
    def exact(self) -> bool:
        """True while every value is kept."""
        if self._pending:
            self._flush()
        return self._stride == 1

    def __len__(self) -> int:
        return self.n

    def percentiles(self, qs: Sequence[float] = (50, 99)) -> dict[str, float | None]:
        out = percentiles(self.values, qs)
        if self.n and out["max"] is not None:
            out["max"] = self.max
        return out

    def distribution(self) -> dict[str, float | int | None]:
        """:func:`distribution` of the values kept, with the exact count and maximum."""
        out = distribution(self.values)
        if out.get("max") is not None and math.isfinite(self.max):
            out["max"] = self.max
        if not self.exact:  # the sample's size is not the count
            out["n"] = self.n
        return out


#: Commands remembered for their send stamps (a ring: a delivery is reported within seconds;
#: 1024 commands are 100 s at 10 Hz).
_STAMP_RING = 1 << 10

#: How long an agent may take to report a command's fate [s]: its routine link events wait up to
#: ``wire.LINK_BATCH_PERIOD_S`` for their batch, which goes out with a report (one period
#: later at most), plus the trip. A command sent this close to the newest link event of the
#: fleet with no event yet is in flight, left out of the delivery ratio rather than counted lost.
LINK_SETTLE_S = 2 * LINK_BATCH_PERIOD_S


class LinkAccount:
    """One robot's link, from the commands the controller sent and the agent's link events.

    Feed :meth:`on_command` (seq, stamp) for every command sent and :meth:`on_events` with the
    events of every link batch, commands before the batches that report them (file order, or
    the run's). Memory: a byte per command and per state report (their flags), a ring of recent
    send stamps, bounded delay distributions; with ``keep_series``, also the timeline of
    deliveries, drops, stale commands and watchdog stops (``fleet-log plot``).

    Beside the delivery ratio it counts what ``fleet-log info`` shows: ``reordered`` (a first
    delivery to the firmware of a seq older than one already delivered) and
    ``delivery_delays`` (first arrival at the firmware - send stamp [s]).
    """

    def __init__(self, robot_id: int, keep_series: bool = False) -> None:
        self.robot_id = robot_id
        self._cmd = bytearray()
        self._state = bytearray()
        # the counts of the flags, kept as they are set (a live view reads them every tick)
        self._sent = self._delivered = self._dropped = self._seen = 0
        self._states_reported = self._states_ok = 0
        self._ring_seq = array("q", [-1]) * _STAMP_RING  # C arrays: 16 KiB per robot, whatever the run
        self._ring_stamp = array("d", [0.0]) * _STAMP_RING
        self.kinds: dict[str, int] = {}
        self.commands_logged = 0
        #: whole-path delay of each delivered command [s]: arrival at the agent's firmware - send stamp
        self.path_delays = Quantiles()
        #: emulated one-way delays drawn for command copies and for state reports [s]
        self.link_delays = Quantiles()
        self.state_link_delays = Quantiles()
        #: first arrival of each command at the firmware (a ``delivered`` event) - send stamp [s]
        self.delivery_delays = Quantiles()
        self.rejected = 0
        self.reordered = 0
        self._max_delivered = -1
        self.keep_series = bool(keep_series)
        #: with keep_series: (send stamp, delay) of first deliveries; times of drops, stale, watchdog stops
        self.delivered_series: list[tuple[float, float]] = []
        self.event_times: dict[str, list[float]] = {"dropped": [], "stale": [], "watchdog": []}
        #: the newest event time of this robot's batches [s] (-inf before the first)
        self.latest_t = -math.inf
        #: commands sent after this time [s] whose fate no batch reported are in flight
        #: (:func:`settle`); None: every command sent counts
        self.settle_after: float | None = None

    def adopt(self, other: LinkAccount) -> None:
        """Take the state of ``other``, the same robot's account fed where this one was not (the
        other part of a split log read, :func:`fleet.log.reader.read_log`)."""
        if other.robot_id != self.robot_id:
            raise ValueError(f"robot {other.robot_id}'s account is not robot {self.robot_id}'s")
        if self.commands_logged or self.latest_t != -math.inf:
            raise ValueError(f"robot {self.robot_id}'s account was fed: it cannot take another's")
        self.__dict__.update(other.__dict__)

    # -- inputs
    def on_command(self, seq: int, stamp: float) -> None:
        self.commands_logged += 1
        flags = self._cmd
        if 0 <= seq < len(flags):  # _mark's common case, inline: a tick calls this once per robot
            old = flags[seq]
            flags[seq] = old | _SENT
        else:
            old = _mark(flags, seq, _SENT)
        if old >= 0 and not old & _SENT:
            self._sent += 1
            if old & _DELAYED:
                self._delivered += 1
            slot = seq % _STAMP_RING
            self._ring_seq[slot] = seq
            self._ring_stamp[slot] = stamp

    def on_events(self, events: Sequence[Mapping[str, Any]]) -> None:
        """The events of a link batch, as decoded maps (:func:`fleet.net.wire.decode_link_batch`)."""
        if events:
            self.on_event_rows(event_rows(events))

    def on_event_rows(self, rows: Sequence[LinkEventRow]) -> None:
        """The events of a link batch as ``(event, t, seq, delay)`` rows
        (:func:`fleet.net.wire.link_event_rows`)."""
        if not rows:
            return
        cmd, state, kinds = self._cmd, self._state, self.kinds
        last = rows[-1][1]
        if last > self.latest_t:
            self.latest_t = last
        ring_seq, ring_stamp, series = self._ring_seq, self._ring_stamp, self.keep_series
        # each distribution's values gathered in order and added at once (Quantiles.extend)
        link_delays, path_delays, state_delays, delivery_delays = [], [], [], []
        delivered = dropped = seen = reported = states_ok = 0
        # _mark's common case inline for the three routine events (a seq already in the flags)
        n_cmd, n_state = len(cmd), len(state)
        for name, t, seq, delay in rows:
            kinds[name] = kinds.get(name, 0) + 1
            if name == "delayed":
                if delay is not None:
                    link_delays.append(delay)
                if 0 <= seq < n_cmd:
                    old = cmd[seq]
                    cmd[seq] = old | _DELAYED
                else:
                    old = _mark(cmd, seq, _DELAYED)
                    n_cmd = len(cmd)
                if old >= 0 and not old & _DELAYED:
                    if old & _SENT:
                        delivered += 1
                    if not old & _DROPPED:
                        seen += 1
                    if delay is not None:
                        slot = seq % _STAMP_RING
                        if ring_seq[slot] == seq:
                            path_delays.append(t + delay - ring_stamp[slot])
            elif name == "state_delayed":
                if 0 <= seq < n_state:
                    old = state[seq]
                    state[seq] = old | _STATE_OK
                else:
                    old = _mark(state, seq, _STATE_OK)
                    n_state = len(state)
                if old >= 0 and not old & _STATE_OK:
                    states_ok += 1
                    if not old & _STATE_LOST:
                        reported += 1
                if delay is not None:
                    state_delays.append(delay)
            elif name == "delivered":
                if 0 <= seq < n_cmd:
                    old = cmd[seq]
                    cmd[seq] = old | _DELIVERED
                else:
                    old = _mark(cmd, seq, _DELIVERED)
                    n_cmd = len(cmd)
                if old >= 0 and not old & _DELIVERED:
                    if seq < self._max_delivered:
                        self.reordered += 1
                    else:
                        self._max_delivered = seq
                    slot = seq % _STAMP_RING
                    if ring_seq[slot] == seq:
                        delay = t - ring_stamp[slot]
                        delivery_delays.append(delay)
                        if series:
                            self.delivered_series.append((ring_stamp[slot], delay))
            elif name == "dropped":
                old = _mark(cmd, seq, _DROPPED)
                n_cmd = len(cmd)
                if old >= 0 and not old & _DROPPED:
                    dropped += 1
                    if not old & _DELAYED:
                        seen += 1
                if series:
                    self.event_times["dropped"].append(t)
            elif name == "state_dropped":
                old = _mark(state, seq, _STATE_LOST)
                n_state = len(state)
                if old >= 0 and not old & (_STATE_OK | _STATE_LOST):
                    reported += 1
            elif name == "rejected":
                self.rejected += 1
            elif series and (name == "stale" or name == "watchdog"):
                self.event_times[name].append(t)
        self._delivered += delivered
        self._dropped += dropped
        self._seen += seen
        self._states_reported += reported
        self._states_ok += states_ok
        if link_delays:
            self.link_delays.extend(link_delays)
        if path_delays:
            self.path_delays.extend(path_delays)
        if state_delays:
            self.state_link_delays.extend(state_delays)
        if delivery_delays:
            self.delivery_delays.extend(delivery_delays)

    # -- counts
    @property
    def sent(self) -> int:
        """Distinct commands sent."""
        return self._sent

    @property
    def delivered(self) -> int:
        """Distinct commands sent that the link delivered (each counted once, duplicates or not;
        a command the controller did not send -- another controller's -- is not one)."""
        return self._delivered

    @property
    def dropped(self) -> int:
        """Distinct commands the link lost."""
        return self._dropped

    @property
    def seen(self) -> int:
        """Distinct commands the agent's link model saw (delivered or dropped), rejects included."""
        return self._seen + self.rejected

    @property
    def in_flight(self) -> int:
        """Commands sent after :attr:`settle_after` whose fate no link batch reported yet."""
        if self.settle_after is None:
            return 0
        seqs = np.frombuffer(self._ring_seq, np.int64)
        stamps = np.frombuffer(self._ring_stamp, np.float64)
        recent = seqs[(seqs >= 0) & (stamps > self.settle_after)]
        if recent.size == 0:
            return 0
        flags = np.frombuffer(self._cmd, np.uint8)  # a view, released on return
        return int(np.count_nonzero(flags[recent] & (_DELAYED | _DROPPED) == 0))

    @property
    def sent_settled(self) -> int:
        """Distinct commands sent, less those still :attr:`in_flight`."""
        return self.sent - self.in_flight

    @property
    def delivery_ratio(self) -> float | None:
        sent = self.sent_settled
        return self.delivered / sent if sent else None

    @property
    def states_reported(self) -> int:
        return self._states_reported

    @property
    def states_delivered(self) -> int:
        return self._states_ok

    @property
    def uplink_delivery_ratio(self) -> float | None:
        reported = self.states_reported
        return self.states_delivered / reported if reported else None


def _fleet_ratio(accounts: Iterable[LinkAccount], numerator: str, denominator: str) -> float | None:
    num = den = 0
    for a in accounts:
        num += getattr(a, numerator)
        den += getattr(a, denominator)
    return num / den if den else None


def settle(accounts: Iterable[LinkAccount]) -> None:
    """Mark as in flight the commands sent within :data:`LINK_SETTLE_S` of the fleet's newest link
    event whose fate is not reported yet (the end of a run or log: their batches may not be out)."""
    accounts = list(accounts)
    latest = max((a.latest_t for a in accounts), default=-math.inf)
    for a in accounts:
        a.settle_after = latest - LINK_SETTLE_S if latest > -math.inf else None


def fleet_delivery_ratio(accounts: Iterable[LinkAccount]) -> float | None:
    """Distinct commands delivered over distinct commands sent (less those in flight, see
    :func:`settle`), summed over robots (None: none sent)."""
    return _fleet_ratio(accounts, "delivered", "sent_settled")


def fleet_uplink_delivery_ratio(accounts: Iterable[LinkAccount]) -> float | None:
    """Distinct states the uplinks delivered over distinct states reported, summed over robots."""
    return _fleet_ratio(accounts, "states_delivered", "states_reported")


def percentiles(values: Sequence[float] | np.ndarray, qs: Sequence[float] = (50, 99)) -> dict[str, float | None]:
    """``{"p50": ..., "p99": ..., "max": ...}`` of the finite values (None for each when there are none)."""
    a = np.asarray(values, float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {**{f"p{q:g}": None for q in qs}, "max": None}
    return {**{f"p{q:g}": float(v) for q, v in zip(qs, np.percentile(a, qs))}, "max": float(a.max())}


def distribution(values: Sequence[float] | np.ndarray) -> dict[str, float | int | None]:
    """``{"n", "mean", "p50", "p90", "p99", "max"}`` of the finite values (``fleet-log info``)."""
    a = np.asarray(values, float)
    a = a[np.isfinite(a)]
    return {"n": int(a.size), "mean": float(a.mean()) if a.size else None, **percentiles(a, (50, 90, 99))}
