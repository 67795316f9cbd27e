"""The live Foxglove view of a real-time run (``fleet-controller --live [HOST:]PORT``).

:class:`LiveView` is a run sink (:class:`fleet.run.loop.RunSink`) beside the MCAP log and the
summary digest. It starts a Foxglove WebSocket server with the ``foxglove-sdk`` package (its
``foxglove.sdk.v1`` subprotocol) on its own SDK context, with one JSON channel per topic of
:mod:`fleet.log.foxglove` -- the builders ``fleet-log export --format foxglove`` uses too.

Off the tick path
-----------------
The loop's calls (``command``, ``received``, ``tick``, ``event``) only append a reference to
what they were handed to a bounded deque -- a full deque drops the item and counts it; nothing
blocks, nothing is built, encoded or handed to the SDK there. A tick to publish (every
``rate_hz / live_rate`` ticks) and an event (rare) also set a flag. One publisher thread wakes
on it, drains the deque in order through :class:`~fleet.log.foxglove.FleetView`, and logs the
messages on the SDK channels, building only those some viewer subscribed to. The SDK queues each message per
client and drops the oldest for a slow one (``message_backlog_size``), so a slow or vanished
viewer never reaches back into the publisher, let alone into the loop.

The publisher shares the interpreter (and its GIL) with the loop, so it keeps out of the way of
the next tick: it works right after a tick, and it does not start an item within
:data:`QUIET_S` of the next scheduled tick (it waits until the tick is past). While the view
runs, the interpreter's switch interval is at most :data:`SWITCH_S` (CPython's default is 5 ms):
should the publisher still hold the GIL when a tick is due (a long item, a busy host), the loop
gets it back within that.

:meth:`LiveView.close` (always called, on a fault too) publishes what is still queued (the stop
event among it), stops the thread and the server. The SDK's stop waits for every viewer's
connection to close, which for a viewer that stopped reading takes up to a minute: close waits
at most :data:`STOP_TIMEOUT_S` for it and leaves the rest to a daemon thread.
"""

from __future__ import annotations

import contextlib
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import foxglove

from fleet.errors import ConfigError, RuntimeFault
from fleet.log.foxglove import LOG_TOPIC, VIEW_CHANNELS, FleetView, ViewMessage, as_logged, encode
from fleet.log.viewfile import event_record
from fleet.net.samples import Received, loop_switch_interval

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "MAX_QUEUE", "QUIET_S", "LiveOptions", "parse_live", "LiveView",
           "open_live"]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: Items the loop may queue for the publisher before new ones are dropped (and counted).
MAX_QUEUE = 20_000
#: The publisher does not start work closer than this to the next scheduled tick [s] ...
QUIET_S = 0.003
#: ... and waits until this long after it [s].
AFTER_TICK_S = 0.002
#: The tag of a command in the publisher's queue (beside events (t, name, fields), samples, ticks).
_COMMAND = "command"
#: The interpreter's switch interval while the view runs, at most [s].
SWITCH_S = 0.001
#: Messages the SDK buffers per viewer before it drops the oldest.
BACKLOG = 256
#: How long close() waits for the publisher to drain [s].
CLOSE_TIMEOUT_S = 5.0
#: How long close() lets the server send its last messages to a connected viewer [s].
FLUSH_S = 0.2
#: How long close() waits for the server to stop (it closes each viewer's connection) [s].
STOP_TIMEOUT_S = 1.0

_HOST = re.compile(r"^[A-Za-z0-9._-]+$")


@dataclass(frozen=True)
class LiveOptions:
    """Where the live view listens and how often it publishes: host, port (0: any free one),
    rate_hz (None: every tick)."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    rate_hz: float | None = None

    @property
    def address(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"


def parse_live(text: str, flag: str = "--live") -> tuple[str, int]:
    """``[HOST:]PORT`` (``[::1]:8765`` for an IPv6 address) -> (host, port); ConfigError naming ``flag``."""
    value = text.strip()
    host, port_text = DEFAULT_HOST, value
    if value.startswith("["):
        m = re.fullmatch(r"\[([0-9A-Fa-f:.]+)\]:(.*)", value)
        if m is None:
            raise ConfigError(flag, "expected [HOST:]PORT, e.g. 8765, 127.0.0.1:8765 or [::1]:8765", text)
        host, port_text = m.group(1), m.group(2)
    elif ":" in value:
        host, port_text = value.rsplit(":", 1)
        if not _HOST.match(host):
            raise ConfigError(flag, f"{host!r} is not a host name or address (expected [HOST:]PORT)", text)
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(flag, "expected [HOST:]PORT with a port number, e.g. 127.0.0.1:8765", text) from None
    if not 0 <= port <= 65535:
        raise ConfigError(flag, "the port must be 0 to 65535 (0: any free port)", text)
    return host, port


class LiveView:
    """The live view: a run sink feeding a Foxglove WebSocket server (see the module docstring).

    Parameters
    ----------
    view : the view of the run (:meth:`FleetView.from_config`).
    options : :class:`LiveOptions`.
    tick_rate_hz : the loop's rate (the publishing rate is this divided by a whole number).
    now : the loop's clock (wall time [s]), to keep clear of the next tick.
    name : the server's name, shown by Foxglove.
    """

    def __init__(self, view: FleetView, options: LiveOptions, tick_rate_hz: float,
                 now: Callable[[], float] = time.time, name: str = "fleet-controller") -> None:
        self.view = view
        self.options = options
        self.period = 1.0 / tick_rate_hz
        rate = options.rate_hz or tick_rate_hz
        self.every = max(1, int(round(tick_rate_hz / rate)))
        self.now = now
        self.name = name
        self.dropped = 0
        self.published = 0
        self.errors = 0
        self.last_error: str | None = None
        self.port: int | None = None
        self.stop_pending = False  # the server was still closing a viewer's connection when close() returned
        self._items: deque = deque()
        self._wake = threading.Event()
        self._closing = False
        self._ticks = 0
        self._next_tick = 0.0  # scheduled time of the loop's next tick (written by the loop)
        self._server = None
        self._thread: threading.Thread | None = None
        self._channels: dict[str, Any] = {}
        self._context = None
        self._switch: contextlib.ExitStack | None = None  # the short switch interval, while it runs

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> LiveView:
        """Bind the server and start the publisher; RuntimeFault (exit 3) if the port cannot be had."""
        ctx = self._context = foxglove.Context()  # held: the server and the channels live as long as it does
        o = self.options
        try:
            self._server = foxglove.start_server(name=self.name, host=o.host, port=o.port, context=ctx,
                                                 message_backlog_size=BACKLOG)
        except Exception as exc:  # the SDK raises RuntimeError("FoxgloveError: Failed to bind port: ...")
            text = str(exc).removeprefix("FoxgloveError: ")
            raise RuntimeFault(f"--live {o.address}: cannot start the Foxglove server: {text}") from None
        self.port = self._server.port
        self._channels = {topic: foxglove.Channel(topic, schema=schema, context=ctx) for topic, schema in VIEW_CHANNELS}
        self._switch = contextlib.ExitStack()
        self._switch.enter_context(loop_switch_interval(SWITCH_S))
        self._thread = threading.Thread(target=self._publish_loop, name="foxglove-live", daemon=True)
        self._thread.start()
        return self

    @property
    def url(self) -> str:
        host = self.options.host if self.options.host not in ("0.0.0.0", "::") else "127.0.0.1"
        host = f"[{host}]" if ":" in host else host
        return f"ws://{host}:{self.port}"

    def close(self) -> None:
        """Publish what is queued, stop the publisher and the server (idempotent)."""
        self._closing = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(CLOSE_TIMEOUT_S)
            self._thread = None
            if any(ch.has_sinks() for ch in self._channels.values()):
                time.sleep(FLUSH_S)  # the run is over: let the server send the last messages
        if self._server is not None:  # the SDK's stop waits for every viewer to close; a stalled one
            server, self._server = self._server, None  # can take a minute: never wait more than STOP_TIMEOUT_S
            stopper = threading.Thread(target=_stop_quietly, args=(server,), name="foxglove-stop", daemon=True)
            stopper.start()
            stopper.join(STOP_TIMEOUT_S)
            self.stop_pending = stopper.is_alive()
        for ch in self._channels.values():
            try:
                ch.close()
            except Exception:
                pass
        self._channels = {}
        self._context = None
        if self._switch is not None:  # the interval before start() back
            self._switch.close()
            self._switch = None

    # ------------------------------------------------------------------ the sink (the loop's thread)

    def _put(self, item: Any) -> None:
        items = self._items
        if len(items) >= MAX_QUEUE:
            self.dropped += 1
            return
        items.append(item)

    def commands(self, stamp: float, sent) -> None:
        for robot_id, payload, _, command in sent:
            self._put((_COMMAND, robot_id, payload, command))

    def received(self, item: Received) -> None:
        self._put(item)

    def estop(self, payload: bytes, t: float) -> None:
        pass  # the fault and stop events say why

    def tick(self, record) -> None:
        self._next_tick = record.t - record.lateness_s + self.period
        k = self._ticks
        self._ticks = k + 1
        if k % self.every:
            return
        self._put(record)
        self._wake.set()

    def event(self, t: float, name: str, **fields: Any) -> None:
        if name == "start":  # the first tick is due at t0
            self._next_tick = float(fields.get("t0", t))
        self._put((t, name, fields))
        self._wake.set()  # events are rare: shown at once (the stop event while the server is up)

    def flush_point(self) -> None:
        pass

    # ------------------------------------------------------------------ the publisher thread

    def _publish_loop(self) -> None:
        items, wake = self._items, self._wake
        while True:
            wake.wait()
            wake.clear()
            closing = self._closing
            while items:
                if not closing:
                    self._keep_clear_of_tick()
                item = items.popleft()
                try:
                    self._handle(item)
                except Exception as exc:  # never let a bad item end the view
                    self.errors += 1
                    self.last_error = f"{type(exc).__name__}: {exc}"
            if closing:
                return

    def _handle(self, item: Any) -> None:
        view = self.view
        if isinstance(item, Received):
            message = item.message  # decoded by the loop: the bytes are not needed (nor encoded)
            view.received(item.key, as_logged(item.t), item.payload if message is None else None, message)
        elif isinstance(item, tuple):
            if item[0] is _COMMAND:
                view.command(*item[1:])
            else:
                self._log(view.event(event_record(*item)))
        else:  # a TickRecord
            subscribed = [topic for topic, ch in self._channels.items() if topic != LOG_TOPIC and ch.has_sinks()]
            self._log(view.tick(item.diagnostics(view=True), subscribed))

    def _keep_clear_of_tick(self) -> None:
        """Wait until the next tick is past if it is due within :data:`QUIET_S`."""
        nxt = self._next_tick
        left = nxt - self.now()
        if left < QUIET_S and left > -self.period:
            time.sleep(max(left, 0.0) + AFTER_TICK_S)

    def _log(self, messages: list[ViewMessage]) -> None:
        channels = self._channels
        for m in messages:
            ch = channels[m.topic]
            if ch.has_sinks():
                ch.log(encode(m.message), log_time=m.log_time_ns)
                self.published += 1

    def report(self) -> str:
        """One line on what the view did."""
        text = f"live view {self.url}: {self.published} messages published, {self.dropped} items dropped"
        if self.errors:
            text += f", {self.errors} not published (last: {self.last_error})"
        if self.stop_pending:
            text += "; a viewer that stopped reading was left to time out"
        return text


def _stop_quietly(server) -> None:
    try:
        server.stop()
    except Exception:
        pass


def open_live(config, options: LiveOptions | None, now: Callable[[], float] = time.time) -> LiveView | None:
    """The started live view of a run of ``config`` (a :class:`fleet.config.FleetConfig`), or
    None without ``options``; RuntimeFault if its server cannot start."""
    if options is None:
        return None
    return LiveView(FleetView.from_config(config), options, config.rate_hz, now).start()
