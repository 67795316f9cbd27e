"""Clocks, received samples, the callback-fed sample queue and the stop flag. No Zenoh here.

The run loop (:mod:`fleet.run.loop`) and the agent loop see time only through a :class:`Clock`
and samples only through a :class:`SampleQueue`. :class:`WallClock` is real time; the
virtual-time runner provides a clock of its own (:class:`fleet.run.virtual.VirtualClock`) whose
waits advance the simulation instead of sleeping, so both loops run unchanged in virtual time.
"""

from __future__ import annotations

import collections
import contextlib
import gc
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

from fleet.net.wire import ROWS_OF

__all__ = ["Clock", "WallClock", "Received", "received_many_of", "SampleQueue", "LocalQueue", "StopFlag", "STOP_SIGNALS",
           "stop_on_signals", "streaming_gc", "loop_switch_interval", "LOOP_SWITCH_S", "keep_heap", "KEPT_HEAP",
           "keep_thread_state"]

#: The signals that stop a run (or a sweep) cleanly.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Received:
    """One received sample.

    Attributes
    ----------
    tag : str
        What the subscriber was declared for (e.g. ``"cmd"``, ``"estop"``); chosen by the caller.
    key : str
        The sample's key expression.
    t : float
        Receive time [s] on the queue's clock, taken in the callback.
    payload : bytes
        The bytes on the wire. An in-process transport hands the decoded ``message`` alone and
        the payload is encoded from it when first read (:func:`fleet.net.wire.encode_message`:
        the bytes its publisher would put), so a virtual-time run with no log encodes nothing.
    message : optional
        The payload already decoded (a :class:`fleet.net.wire.State`, ``Truth`` or link batch),
        when an in-process transport has it; a consumer decodes ``payload`` otherwise.
    """

    __slots__ = ("tag", "key", "t", "_payload", "message")

    def __init__(self, tag: str, key: str, t: float, payload: bytes | None, message: Any = None) -> None:
        if payload is None and message is None:
            raise ValueError("a received sample needs its payload or its decoded message")
        self.tag, self.key, self.t, self._payload, self.message = tag, key, t, payload, message

    @property
    def payload(self) -> bytes:
        payload = self._payload
        if payload is None:
            from fleet.net.wire import encode_message

            payload = self._payload = encode_message(self.tag, self.message)
        return payload

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Received):
            return NotImplemented
        return (self.tag, self.key, self.t, self.payload) == (other.tag, other.key, other.t, other.payload)

    __hash__ = None  # mutable cache inside: not hashable

    def __repr__(self) -> str:
        return f"Received(tag={self.tag!r}, key={self.key!r}, t={self.t!r}, payload={self.payload!r})"


@runtime_checkable
class Clock(Protocol):
    """The time a loop runs on. Real-time and virtual-time runners both provide one.

    ``guard_s`` : how early a loop stops waiting for samples before a deadline and sleeps to it
    instead (the wake-up slack of the clock; 0 for a clock that wakes exactly).
    ``prepare_s`` (optional, default 0) : how early before a tick the loop has its core prepare
    the tick's work from the samples in so far (the latency compensation's prediction), so the
    tick itself redoes only what the samples after it change; 0: at the tick (a virtual clock,
    where a tick costs no time on its own clock).
    """

    guard_s: float

    def now(self) -> float:
        """Current time [s]."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return at time ``t`` [s] (at once if it has passed)."""
        ...

    def wait(self, samples: SampleQueue, timeout: float) -> list[Received]:
        """Samples that arrive within ``timeout`` [s]: everything queued once the first one is
        there, oldest first; [] when none came."""
        ...


class WallClock:
    """Wall-clock time, ``time.time()`` [s since the Unix epoch].

    Stamps taken by different processes on one host are directly comparable (which
    latency measurements between controller and agents rely on); across hosts they are as good
    as the hosts' clock synchronisation.
    """

    #: Samples arriving this close to a deadline wait until after it: the loop sleeps to the
    #: deadline instead, so an OS wake-up of a millisecond or so never makes a tick late.
    guard_s = 0.0015
    #: The latency compensation predicts every robot this long before a tick (at least; the loop
    #: starts it twice its last duration early), then at the tick only the robots whose state
    #: came after: a 100-robot prediction takes about 2 ms, most of a compensated tick.
    prepare_s = 0.004

    def now(self) -> float:
        return time.time()

    def sleep_until(self, t: float) -> None:
        dt = t - time.time()
        if dt > 0:
            time.sleep(dt)

    def wait(self, samples: SampleQueue, timeout: float) -> list[Received]:
        first = samples.get(timeout)
        if first is None:
            return []
        rest = samples.drain()
        rest.insert(0, first)
        return rest


def received_many_of(sink: Any) -> Callable[[list[Received]], None]:
    """``sink.received_many`` (a batch of samples, in order), or, for a sink whose class has none
    (a test's, or one written for :func:`fleet.run.virtual.run_virtual`), ``sink.received`` of
    each sample in turn.

    A sink whose class does not set ``takes_rows`` gets the robots' own samples in place of each
    in-process rows sample (:func:`expand_rows`)."""
    if getattr(type(sink), "received_many", None) is not None:
        many = sink.received_many
    else:
        received = sink.received

        def many(items: list[Received]) -> None:
            for item in items:
                received(item)

    if getattr(type(sink), "takes_rows", False):
        return many

    def expanded(items: list[Received]) -> None:
        many(expand_rows(items))

    return expanded


def expand_rows(items: list[Received]) -> list[Received]:
    """``items`` with each in-process rows sample (:class:`~fleet.net.wire.TruthRows`,
    :class:`~fleet.net.wire.StateRows`) as one sample per robot, at its time, in its place
    (``items`` itself when there is none)."""
    if not any(item.tag in ROWS_OF for item in items):
        return items
    out: list[Received] = []
    for item in items:
        single = ROWS_OF.get(item.tag)
        if single is not None:
            t = item.t
            out.extend(Received(single, key, t, None, message) for _, key, message in item.message.messages())
        else:
            out.append(item)
    return out


class SampleQueue:
    """A bounded queue fed by Zenoh subscriber callbacks and drained by one loop.

    The callback made by :meth:`callback` only stamps the receive time, copies the payload bytes
    and appends to a deque (atomic under the GIL: no lock per sample, where ``queue.Queue`` takes
    one per put and per get); a full queue drops the sample and counts it (``dropped``). It never
    blocks the Zenoh thread and never calls Zenoh. Several subscribers can share one queue, so a
    loop waits on one thing with a timeout (through its clock, :meth:`Clock.wait`) and takes
    everything queued in one :meth:`drain`.

    The wake-up: a producer appends, then sets the event if it is clear; the consumer clears the
    event, then looks at the deque before waiting. Either order of the two leaves no sample
    unseen.
    """

    def __init__(self, maxsize: int = 4096, clock: Clock | None = None) -> None:
        self._items: collections.deque[Received] = collections.deque()
        self._ready = threading.Event()
        self.maxsize = int(maxsize)
        self._clock = clock or WallClock()
        self.dropped = 0

    def callback(self, tag: str):
        """A subscriber callback that enqueues ``Received(tag, key, t, payload)``."""
        now = self._clock.now
        put = self.put

        def on_sample(sample) -> None:
            put(Received(tag, str(sample.key_expr), now(), sample.payload.to_bytes()))

        return on_sample

    def put(self, item: Received) -> None:
        """Enqueue without blocking (drops and counts when full)."""
        items = self._items
        if len(items) >= self.maxsize:
            self.dropped += 1
            return
        items.append(item)
        ready = self._ready
        if not ready.is_set():
            ready.set()

    def get(self, timeout: float | None) -> Received | None:
        """The next sample, waiting at most ``timeout`` seconds (``None``: forever); None if none."""
        items = self._items
        if not items:
            if timeout is not None and timeout <= 0:
                return None
            self._ready.clear()
            if not items:
                self._ready.wait(timeout)
        try:
            return items.popleft()
        except IndexError:
            return None

    def drain(self) -> list[Received]:
        """Every sample queued now, oldest first, without waiting."""
        items = self._items
        out = []
        pop = items.popleft
        for _ in range(len(items)):
            out.append(pop())
        return out

    def __len__(self) -> int:
        return len(self._items)

    def backlog_s(self, now: float) -> float:
        """How long the oldest queued sample has waited [s] (0 when none waits)."""
        items = self._items
        try:
            return max(now - items[0].t, 0.0)
        except IndexError:
            return 0.0


class LocalQueue:
    """The :class:`SampleQueue` interface for one thread (a virtual-time run): a deque, no locks."""

    def __init__(self) -> None:
        self._q: collections.deque[Received] = collections.deque()
        self.dropped = 0

    def put(self, item: Received) -> None:
        self._q.append(item)

    def get(self, timeout: float | None) -> Received | None:
        return self._q.popleft() if self._q else None

    def drain(self) -> list[Received]:
        items = list(self._q)
        self._q.clear()
        return items

    def __len__(self) -> int:
        return len(self._q)

    def backlog_s(self, now: float) -> float:
        """0: a virtual world hands the loop only what is due, and the loop takes it all."""
        return 0.0


class StopFlag:
    """Set by signal handlers or code; read by a loop. The first reason set is kept."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = ""

    def set(self, reason: str) -> None:
        if not self._event.is_set():
            self.reason = reason
            self._event.set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._event.wait(timeout)

    def __bool__(self) -> bool:
        return self._event.is_set()


@contextlib.contextmanager
def stop_on_signals(stop: StopFlag, signals=(signal.SIGINT, signal.SIGTERM)):
    """Within the block, the given signals set ``stop`` (with the signal's name) instead of
    killing the process; the previous handlers come back on exit."""

    def handler(signum: int, _frame) -> None:
        stop.set(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, handler) for sig in signals}
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


#: The interpreter's switch interval while a real-time loop runs, at most [s] (CPython's is 5 ms).
LOOP_SWITCH_S = 0.001


@contextlib.contextmanager
def loop_switch_interval(interval_s: float = LOOP_SWITCH_S):
    """The interpreter's switch interval at most ``interval_s`` while a real-time loop runs, the
    previous one restored on exit. The loop shares the GIL with its process's other Python
    threads (the log writer's, Zenoh's callbacks): one that asks for it waits for the switch
    interval, and so does the loop when it wants the GIL back. At CPython's 5 ms a tick's compute
    took up to 5 ms longer whenever the log writer's thread ran beside it (the compensated 100-robot
    run's p99)."""
    previous = sys.getswitchinterval()
    sys.setswitchinterval(min(previous, interval_s))
    try:
        yield
    finally:
        sys.setswitchinterval(previous)


#: glibc ``mallopt`` parameters of :func:`keep_heap`, and their values: the heap is never given
#: back (``M_TRIM_THRESHOLD``), grows in 64 MiB steps (``M_TOP_PAD``), and blocks up to 32 MiB
#: (glibc's largest threshold) come from it instead of mmap of their own (``M_MMAP_THRESHOLD``).
KEPT_HEAP = {"M_TRIM_THRESHOLD": (-1, 2**31 - 1), "M_TOP_PAD": (-2, 64 << 20), "M_MMAP_THRESHOLD": (-3, 32 << 20)}


def keep_heap() -> bool:
    """Make this process's C heap grow in large steps and never shrink, so that a real-time loop
    makes no memory-mapping system calls once it is warm (``mallopt``, as real-time Linux
    programs set it). True where applied (glibc).

    Why: with glibc's defaults the controller's loop moved its heap's end (``brk``) about 20
    times a second, growing a few hundred KiB and trimming a few MiB back. Each such call
    changes the process's memory map under its exclusive lock, and waits for any kernel thread
    walking the process's pages -- here DAMON's page scanner (kdamond, which this VM's kernel
    runs for proactive reclaim). Beside two busy processes the loop's thread sat in that wait
    (uninterruptible, ``brk`` -> ``vma_prepare``) for up to 263 ms, its Zenoh receive threads
    behind it on page faults: the stalls that missed ticks. Memory stays at its high-water mark,
    which a controller that runs for hours reaches in its first minute. Applies to the whole
    process, for its remaining life."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (macOS, musl): nothing to set
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = True
    for param, value in KEPT_HEAP.values():
        ok &= mallopt(param, value) == 1
    return ok


_pinned = threading.local()


def keep_thread_state(callback: Callable[[Any], None]) -> Callable[[Any], None]:
    """``callback``, for calls from threads Python did not start (Zenoh's), keeping each such
    thread's Python thread state from one call to the next.

    A native thread calling into Python gets a thread state for that call only
    (``PyGILState_Ensure``/``Release``): CPython 3.11 creates it, maps a 16 KiB frame stack for
    it, and unmaps and deletes both on return. An agent's command callbacks did that hundreds of
    times a second (two memory-map system calls each, which wait behind the kernel's page
    scanner as :func:`keep_heap` describes). On a thread's first call the state is pinned (one
    ``PyGILState_Ensure`` never released), so later calls only take the GIL. The states live
    until the interpreter ends; Zenoh's threads are a fixed pool."""
    import ctypes

    ensure = ctypes.pythonapi.PyGILState_Ensure

    def pinned(sample: Any) -> None:
        if not getattr(_pinned, "done", False):
            ensure()  # with the GIL held: only counts this thread's state once more
            _pinned.done = True
        callback(sample)

    return pinned


#: Young-generation threshold while a loop streams messages (CPython's default is 700).
STREAMING_GC_THRESHOLD = (10_000, 50, 50)


@contextlib.contextmanager
def streaming_gc():
    """Garbage collection tuned for a loop that decodes tens of thousands of short-lived
    messages a second: what exists at entry (configuration, models, Zenoh entities) is frozen
    out of the collector's scans, and the young generation is collected every 10,000
    allocations instead of 700. Every decoded msgpack map is a container that counts towards a
    collection, so at 1,000 robots the default settings spent about a quarter of the
    controller's ingest in the collector. Reference cycles are still collected, only later.
    Restores the previous thresholds on exit. Nested or on several threads at once, the
    outermost entry sets them and the last exit restores them."""
    with _streaming_lock:
        _streaming_depth[0] += 1
        if _streaming_depth[0] == 1:
            _streaming_previous[:] = gc.get_threshold()
            gc.freeze()
            gc.set_threshold(*STREAMING_GC_THRESHOLD)
    try:
        yield
    finally:
        with _streaming_lock:
            _streaming_depth[0] -= 1
            if _streaming_depth[0] == 0:
                gc.set_threshold(*_streaming_previous)
                gc.unfreeze()


_streaming_lock = threading.Lock()
_streaming_depth = [0]  # streaming_gc blocks entered and not yet left, in this process
_streaming_previous: list[int] = []  # the thresholds the outermost one found
