"""Zenoh shell: session configuration, QoS-tuned publishers and the command-line flags for both.

Everything that touches Zenoh directly lives here, so the controller and the robot agent share
one way to build a session and one set of QoS choices:

- sessions never use multicast scouting or gossip; peers meet only on explicit endpoints
  (``--listen`` / ``--connect``), which is what a lab with several Wi-Fi hosts needs and what
  CI (no network, no multicast) allows;
- command and state publishers are real-time priority, batched (a tick's burst of commands goes
  out in a few packets) and drop under congestion: a late command is worse than a lost one;
- subscriber callbacks do no work: they stamp the receive time and hand the payload bytes to a
  bounded queue that the owning loop drains (:class:`fleet.net.samples.SampleQueue`).
"""

from __future__ import annotations

import argparse
import json
import re
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from fleet.errors import ConfigError
from fleet.net.samples import Received, keep_thread_state

#: Settings applied unless the ``zenoh`` config block or a ``--zenoh-config`` file sets them.
DEFAULT_SETTINGS: dict[str, Any] = {
    "scouting/multicast/enabled": False,
    "scouting/gossip/enabled": False,
    # Retry quickly: agents and controller start in any order on a lab network.
    "connect/retry": {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2},
}


# --------------------------------------------------------------------------- configuration


def _flatten(obj: Mapping[str, Any], prefix: str = "") -> Iterable[tuple[str, Any]]:
    """Yield ``(path, leaf)`` for a nested mapping; lists and scalars are leaves."""
    for key, value in obj.items():
        path = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, Mapping) and value:
            yield from _flatten(value, path)
        else:
            yield path, value


def _is_unset(conf: zenoh.Config, path: str) -> bool:
    try:
        return json.loads(conf.get_json(path)) is None
    except zenoh.ZError:
        return True  # an intermediate object that is null itself


def _insert(conf: zenoh.Config, path: str, value: Any, origin: str) -> None:
    try:
        conf.insert_json5(path, json.dumps(value))
    except zenoh.ZError as exc:
        raise ConfigError(f"{origin}.{path.replace('/', '.')}",
                          f"not accepted by Zenoh ({_zerror_text(exc)})", value) from None


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error's message without Rust source locations or ``Str("...")`` wrappers."""
    text = re.sub(r"\s+at /\S+?\.rs:\d+\.?", "", str(exc)).strip()
    text = re.sub(r'Str\("(.*?)"\)', r"\1", text)
    text = re.sub(r'Json5Err\(Message \{ msg: "(.*?)", location: .*\}\)', r"\1", text)
    return text


_zerror_text = zenoh_error_text


def zenoh_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    extra: Mapping[str, Any] | None = None,
    mode: str | None = "peer",
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """Build a Zenoh configuration with explicit endpoints and no scouting.

    Precedence, highest first: ``listen``/``connect`` arguments, the ``config_file`` (Zenoh's own
    JSON5 format), ``extra`` (the fleet config's ``zenoh`` block, Zenoh's own keys as a nested
    mapping, e.g. ``{"transport": {"link": {"tls": {...}}}}``), then :data:`DEFAULT_SETTINGS` and
    ``mode``. TLS, user/password authentication and any other Zenoh setting therefore pass
    through unchanged.

    Parameters
    ----------
    listen, connect : sequence of str
        Zenoh endpoints, e.g. ``"tcp/127.0.0.1:7447"``. When neither these, ``extra`` nor the file
        say where to listen, the session does not listen at all (Zenoh's default would listen on
        every interface).
    extra : mapping, optional
        Zenoh settings; unknown keys raise :class:`fleet.errors.ConfigError` naming ``zenoh.<key>``.
    mode : str or None
        ``"peer"`` or ``"client"``, used when not set by ``extra`` or the file.
    config_file : path, optional
        A Zenoh JSON5 configuration file (``--zenoh-config``).

    Raises
    ------
    ConfigError
        A setting Zenoh rejects, or a file it cannot load.
    """
    if config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except (zenoh.ZError, OSError) as exc:
            raise ConfigError("--zenoh-config", f"cannot load {config_file} ({_zerror_text(exc)})") from None
    else:
        conf = zenoh.Config()
    extra = dict(extra or {})
    for path, value in _flatten(extra):
        if config_file is None or _is_unset(conf, path):
            _insert(conf, path, value, "zenoh")
    defaults = dict(DEFAULT_SETTINGS)
    if mode is not None:
        defaults["mode"] = mode
    for path, value in defaults.items():
        if _is_unset(conf, path):
            _insert(conf, path, value, "zenoh")
    if listen:
        _insert(conf, "listen/endpoints", list(listen), "--listen")
    elif config_file is None and "listen" not in extra:
        _insert(conf, "listen/endpoints", [], "--listen")
    if connect:
        _insert(conf, "connect/endpoints", list(connect), "--connect")
    return conf


#: Session modes ``--zenoh-mode`` accepts. ``client`` is for sessions that reach the others only
#: through a ``fleet-router``: a router always forwards to and from its clients, whereas between
#: two peers it forwards only while gossip shows they are not connected to each other (and this
#: project turns gossip off).
SESSION_MODES = ("peer", "client")


def add_zenoh_args(parser: argparse.ArgumentParser, mode: bool = True,
                   no_listen: bool = False) -> argparse.ArgumentParser:
    """Add ``--listen EP...``, ``--connect EP...``, ``--zenoh-config FILE``, (unless ``mode`` is
    false) ``--zenoh-mode peer|client`` and (if ``no_listen``) ``--no-listen`` to ``parser``."""
    group = parser.add_argument_group("zenoh")
    group.add_argument("--listen", "-l", metavar="EP", nargs="+", action="extend", default=[],
                       help="Zenoh endpoint(s) to listen on, e.g. tcp/0.0.0.0:7447")
    group.add_argument("--connect", "-e", metavar="EP", nargs="+", action="extend", default=[],
                       help="Zenoh endpoint(s) to connect to, e.g. tcp/192.168.1.10:7447")
    group.add_argument("--zenoh-config", metavar="FILE", default=None,
                       help="Zenoh JSON5 configuration file (TLS, authentication, ...)")
    if mode:
        group.add_argument("--zenoh-mode", choices=SESSION_MODES, default=None,
                           help="Zenoh session mode (default: the configuration's, else peer); "
                                "client when connecting through a fleet-router")
    if no_listen:
        group.add_argument("--no-listen", action="store_true",
                           help="listen nowhere, whatever --zenoh-config or the zenoh block says "
                                "(fleet-controller gives it to the agents it spawns: they connect to it)")
    return parser


def apply_mode(conf: zenoh.Config, mode: str | None) -> zenoh.Config:
    """Set the session mode from ``--zenoh-mode`` (over the file, the config block and the default)."""
    if mode is not None:
        _insert(conf, "mode", mode, "--zenoh-mode")
    return conf


def zenoh_config_from_args(args: argparse.Namespace, extra: Mapping[str, Any] | None = None) -> zenoh.Config:
    """:func:`zenoh_config` from the options added by :func:`add_zenoh_args`.

    Raises
    ------
    ConfigError
        As :func:`zenoh_config`; ``--no-listen`` with ``--listen``.
    """
    no_listen = getattr(args, "no_listen", False)
    if no_listen and args.listen:
        raise ConfigError("--no-listen", "not with --listen", " ".join(args.listen))
    conf = zenoh_config(listen=args.listen, connect=args.connect, extra=extra,
                        config_file=args.zenoh_config)
    if no_listen:
        _insert(conf, "listen/endpoints", [], "--no-listen")
    return apply_mode(conf, getattr(args, "zenoh_mode", None))


def has_endpoints(conf: zenoh.Config) -> bool:
    """Whether the configuration listens or connects anywhere (else the session is alone)."""
    def endpoints(path: str) -> bool:
        value = json.loads(conf.get_json(path))
        if isinstance(value, dict):
            return any(value.values())
        return bool(value)
    return endpoints("listen/endpoints") or endpoints("connect/endpoints")


# --------------------------------------------------------------------------- publishers

#: QoS of every control-path publication (commands, state reports, e-stop). Not ``express``:
#: an express put is sent on its own, 39 us a put against 2.5 us batched, and a tick's burst of
#: 1,000 commands reached the last agent after 35 ms express against 8 ms batched (zenoh 1.x on
#: loopback; the batch is flushed as soon as the transmit queue is idle, so a lone command is not
#: held back).
REALTIME_QOS: dict[str, Any] = {
    "priority": zenoh.Priority.REAL_TIME,
    "express": False,
    "congestion_control": zenoh.CongestionControl.DROP,
}


#: QoS of the records an agent publishes for the log and the summary (link-event batches): a
#: lost batch loses its events for good, and the delivery it reports with them (a 1,000-robot
#: run on perfect links lost a few percent of them, so its delivery ratio read 0.96-0.99). They
#: block under congestion, briefly: at 250 robots an agent's report instant puts 250 states,
#: 250 truths and up to 250 batches at once, and the data priority's transmit queue filled.
#: States and commands go through the real-time priority's own queue, so a blocked batch never
#: holds one back; and a queue that stays full closes the link after Zenoh's
#: ``congestion_control.block.wait_before_close`` (5 s by default), which both ends see as the
#: peer gone (the controller's lost-agent rule, the agent's controller-gone release).
RECORD_QOS: dict[str, Any] = {
    "priority": zenoh.Priority.DATA,
    "express": False,
    "congestion_control": zenoh.CongestionControl.BLOCK,
}


class ChannelQueue:
    """The :class:`fleet.net.samples.SampleQueue` interface over Zenoh FIFO channels, drained
    by the loop's own thread: no Python runs on Zenoh's threads for a sample.

    A subscriber with a Python callback makes Zenoh's receive threads take the GIL for every
    sample (or wake a Python thread per subscriber, ``indirect``): at 30,000 samples a second (a
    1,000-robot fleet) that cost the controller a whole core in GIL hand-offs, against a tenth
    of one for channels drained in batches (measured on this 2-core machine). Samples wait in a
    Rust FIFO per subscriber (``capacity`` each: a consumer that falls that far behind holds Zenoh
    back instead of losing samples); :meth:`get` drains every channel and, while all are empty,
    sleeps ``poll_s`` between looks. A sample's receive time is the drain's clock reading, at
    most about ``poll_s`` after its arrival while the loop waits. :meth:`drain` hands out at
    most ``batch`` samples (about 9 ms of a 1,000-robot fleet's traffic, about 6 ms to handle): a
    backlog is worked off in slices, with the loop's tick schedule checked between them. Slices
    of 2,048 (about 45 ms to handle) made a 1,000-robot fleet's ticks start up to 99 ms late
    (lateness p50 12 ms) and its states fresh within two periods on 96 % of ticks; slices of 256:
    lateness p50 0.1-0.3 ms, p99 21-24 ms, fresh on 99.7 %.

    :meth:`put` takes samples from other threads (the liveliness callback) as
    :class:`SampleQueue` does.
    """

    def __init__(self, clock: Any, capacity: int = 1 << 16, poll_s: float = 0.0005, batch: int = 256) -> None:
        import collections

        self._clock = clock
        self.capacity = int(capacity)
        self.batch = int(batch)
        self.poll_s = float(poll_s)
        self._channels: list[tuple[str, Any]] = []
        self._items: Any = collections.deque()
        self._turn = 0  # which channel a pull starts with (they take turns)
        self._caught_up_t: float | None = None  # the last pull that emptied every channel
        self._looked_t: float | None = None  # the last pull
        self._longest_gap = 0.0  # the longest time between two pulls since the last caught up [s]
        self.dropped = 0  # a FIFO channel never drops: a full one holds Zenoh's sender back

    def subscribe(self, session: zenoh.Session, key: str, tag: str) -> Any:
        """Declare a subscriber on ``key`` whose samples come out tagged ``tag``."""
        sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(self.capacity))
        self._channels.append((tag, sub))
        return sub

    def clear(self) -> None:
        self._channels = []

    def put(self, item: Received) -> None:
        self._items.append(item)

    def _pull(self) -> None:
        """Move samples from the channels to the local queue until it holds ``batch`` of them
        (so a backlog is handled in slices and the loop's schedule is looked at between them).

        Every channel gets its share of a slice first, then the room left goes to the channels
        that still hold samples, starting from a different one at each pull. Filled channel by
        channel, a backlog of states took every slice: the truth and link channels were not
        drained for seconds, filled up, and a full channel holds Zenoh back -- no state came in
        from any robot (a 1,000-robot run on a loaded machine stopped, every state a second
        old)."""
        items = self._items
        room = self.batch - len(items)
        channels = self._channels
        if room <= 0:
            return
        t = self._clock.now()
        if self._looked_t is not None and t - self._looked_t > self._longest_gap:
            self._longest_gap = t - self._looked_t
        self._looked_t = t
        if not channels or self._caught_up_t is None:  # behind, if at all, since the first look
            self._caught_up_t = t
            self._longest_gap = 0.0
        if not channels:
            return
        start = self._turn % len(channels)
        self._turn += 1
        order = channels[start:] + channels[:start]
        share = max(1, room // len(order))
        for quota in (share, room):  # the shares, then what is left, in the same order
            for tag, sub in order:
                recv = sub.try_recv
                take = min(quota, room)
                while take > 0 and (sample := recv()) is not None:
                    items.append(Received(tag, str(sample.key_expr), t, sample.payload.to_bytes()))
                    take -= 1
                    room -= 1
            if room <= 0:
                return
        self._caught_up_t = t  # room left after the second pass: every channel came up empty
        self._longest_gap = 0.0

    def backlog_s(self, now: float) -> float:
        """How long the channels have held samples the loop did not take [s]: ``now`` minus the
        last pull that emptied every channel (or the first pull; 0 before it). A controller that
        keeps up empties them between bursts; one that does not, never again."""
        return 0.0 if self._caught_up_t is None else max(now - self._caught_up_t, 0.0)

    def stalled_s(self, now: float) -> float:
        """The longest the loop went without looking at its channels since it last emptied them
        [s] (``now`` counts as a look): a loop that fell behind because it did not come round --
        its process got no CPU, was blocked, or one step took that long -- rather than because it
        runs too slowly for its samples, which it looks at every few milliseconds."""
        gap = 0.0 if self._looked_t is None else max(now - self._looked_t, 0.0)
        return max(self._longest_gap, gap)

    def get(self, timeout: float | None) -> Received | None:
        """The next sample, polling at most ``timeout`` seconds (``None``: forever); None if none."""
        items = self._items
        self._pull()
        if not items and timeout is not None and timeout > 0:
            deadline = time.monotonic() + timeout
            while not items:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                time.sleep(min(self.poll_s, left))
                self._pull()
        return items.popleft() if items else None

    def drain(self) -> list[Received]:
        self._pull()
        items = self._items
        pop = items.popleft
        return [pop() for _ in range(len(items))]

    def __len__(self) -> int:
        self._pull()
        return len(self._items)


def declare_queue_subscriber(session: zenoh.Session, key: str, callback: Any) -> zenoh.Subscriber:
    """A subscriber whose callback runs on the Zenoh thread that received the sample.

    zenoh-python runs a plain Python callback on a Python thread of its own per subscriber
    (``indirect``), woken for every sample: an agent of 250 robots has 250 such threads, and their
    wake-ups were over half of its CPU. Our callbacks only stamp the time and append to a
    :class:`fleet.net.samples.SampleQueue` (never block, never call Zenoh), so they run directly,
    each Zenoh thread keeping its Python thread state from one sample to the next
    (:func:`fleet.net.samples.keep_thread_state`).
    """
    return session.declare_subscriber(key, zenoh.handlers.Callback(keep_thread_state(callback), indirect=False))


def declare_realtime_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher with :data:`REALTIME_QOS` (real-time priority, batched, drop on congestion)."""
    return session.declare_publisher(key, **REALTIME_QOS)


def declare_record_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher with :data:`RECORD_QOS` (data priority, batched, block on congestion)."""
    return session.declare_publisher(key, **RECORD_QOS)
