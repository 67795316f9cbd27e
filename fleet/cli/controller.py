"""``fleet-controller``: the lab run in real time over Zenoh (shared/CONTRACTS.md section 1).

::

    fleet-controller --config FILE [--duration S] [--log PATH] [--law NAME] [--no-spawn]
                     [--robots-per-agent K] [--quiet] [--listen EP ...] [--connect EP ...]
                     [--zenoh-mode peer|client] [--zenoh-config FILE] [--agent-zenoh-config FILE]
                     [--live [HOST:]PORT] [--live-rate HZ] [--json]

Agents on other hosts: ``--no-spawn --listen tcp/0.0.0.0:7447`` and, on each robot host,
``robot-agent --config FILE --ids ... --connect tcp/CONTROLLER:7447``; or everyone
``--connect tcp/ROUTER:7447 --zenoh-mode client`` to a ``fleet-router``. With ``--no-spawn`` an
endpoint other hosts can reach is
required (``--listen``, ``--connect``, ``runtime.listen``, the ``zenoh`` block or a Zenoh
configuration file): exit 2 otherwise.

Spawned agents get the controller's Zenoh settings: its session mode, ``--no-listen``, and
``--connect`` to its listen endpoint (peer) or to where it connects (client: a router); they read
``--agent-zenoh-config`` if given (``{id}`` in the name: each agent's robot id, so each robot logs
in as its own user), else ``--zenoh-config``, and the configuration's ``zenoh`` block.

Validates everything first (configuration, flags, log path template, Zenoh settings: exit 2
with one line naming the field, nothing started), then hands over to
:class:`fleet.run.realtime.RealtimeRun`: the log is opened before any robot moves, agents are
spawned (unless ``--no-spawn``) and waited for, the robots are driven for the duration,
stopped, and the summary is written beside the log as ``LOG-STEM.summary.json``. On stdout: a
short report for a person when stdout is a terminal (:mod:`fleet.cli.report`), else (or with
``--json``) the summary JSON, so ``fleet-controller ... | jq .`` works.

``--live [HOST:]PORT`` (``--live`` alone: 127.0.0.1:8765) serves the run to Foxglove while it
goes (:mod:`fleet.run.live`): the formation scene, the errors against their bounds, per-robot
link statistics and the controller's events, at the tick rate or ``--live-rate HZ``. A bad
address is exit 2, a port already taken exit 3, both before any robot moves.

``runtime.on_breach`` (``--on-breach``) is ``stop`` unless the configuration says otherwise: the
first breach of a prescribed bound stops every robot and ends the run (``stopped_by: breach``,
exit 0); ``hold`` holds only the robots of the breached edges and headings; ``continue`` drives on.

Exit codes: 0 the run ended (at its duration, at the first breach under ``on_breach: stop``, or
early on SIGINT/SIGTERM/SIGHUP, which is a normal stop: robots stopped, log finished, summary of
what ran); 2 bad usage or configuration; 3 a runtime fault (an agent lost or a robot not
following under ``runtime.on_agent_loss: stop``, another controller driving or claiming the fleet
(:mod:`fleet.run.claim`), agents that never came up, a log that cannot be written -- a
full disk, EIO, a file size limit (SIGXFSZ is ignored, so the write fails with EFBIG) --, Zenoh
failing to start).
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import sys
from collections.abc import Sequence
from pathlib import Path

import zenoh

from fleet.cli.common import OneLineParser, fail, positive_float, positive_int, run_command
from fleet.cli.report import print_report
from fleet.config import BREACH_POLICIES, LAWS, load_config
from fleet.errors import ConfigError
from fleet.log.layout import resolve_log_path
from fleet.net.samples import stop_on_signals
from fleet.net.transport import add_zenoh_args, apply_mode, zenoh_config, zenoh_error_text
from fleet.run.agents import ID_FIELD, agent_zenoh_file
from fleet.run.live import DEFAULT_HOST, DEFAULT_PORT, LiveOptions, parse_live
from fleet.run.realtime import STOP_SIGNALS, RealtimeRun, RunOptions, StopRequest, agent_endpoint, set_niceness

PROG = "fleet-controller"


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Drive the fleet in real time over Zenoh: spawn one robot-agent per robot, "
                    "wait for all of them, run the formation law at rate_hz for the duration, "
                    "stop every robot, write one MCAP log and print the summary (JSON) on stdout.",
    )
    parser.add_argument("--config", required=True, metavar="FILE", help="fleet configuration (YAML)")
    parser.add_argument("--duration", type=positive_float("--duration"), default=None, metavar="S",
                        help="run length [s] (default: duration_s of the configuration)")
    parser.add_argument("--log", default=None, metavar="PATH",
                        help="MCAP log file, or an existing directory for the configured file name "
                             "(default: logging.mcap, e.g. logs/{name}-{stamp}.mcap)")
    parser.add_argument("--law", default=None, metavar="NAME",
                        help=f"control law, one of {', '.join(LAWS)} (default: controller.law)")
    parser.add_argument("--on-breach", choices=BREACH_POLICIES, default=None,
                        help="what the first breach of a prescribed bound does: stop every robot and end the run, "
                             "hold the robots of the breached edges and headings, or continue "
                             "(default: runtime.on_breach, else stop)")
    parser.add_argument("--no-spawn", action="store_true",
                        help="do not start agents; wait for agents started elsewhere to connect")
    parser.add_argument("--robots-per-agent", type=positive_int("--robots-per-agent"), default=1, metavar="K",
                        help="spawn one robot-agent process per K robots (one Zenoh session each; "
                             "default 1: one process per robot)")
    parser.add_argument("--quiet", "-q", action="store_true",
                        help="no live status line and no progress lines on stderr")
    parser.add_argument("--live", nargs="?", const=f"{DEFAULT_HOST}:{DEFAULT_PORT}", default=None,
                        metavar="[HOST:]PORT",
                        help=f"serve the run live to Foxglove (WebSocket) on HOST:PORT (--live alone: "
                             f"{DEFAULT_HOST}:{DEFAULT_PORT}; HOST defaults to {DEFAULT_HOST}, port 0 picks a free one)")
    parser.add_argument("--live-rate", type=positive_float("--live-rate"), default=None, metavar="HZ",
                        help="publish the live view at HZ, a whole fraction of rate_hz (default: every tick)")
    parser.add_argument("--json", action="store_true",
                        help="print the summary JSON on stdout even on a terminal (default there: a short report)")
    add_zenoh_args(parser)
    parser.add_argument("--agent-zenoh-config", metavar="FILE", default=None,
                        help="Zenoh JSON5 file for the agents it spawns (default: --zenoh-config); {id} in the "
                             "name is each agent's robot id, e.g. robot{id}.json5, one login per robot")
    return parser


def _endpoints(conf, path: str) -> list[str]:
    """The endpoints at ``path`` (``listen/endpoints``, ``connect/endpoints``) of a configuration,
    in its session mode."""
    value = json.loads(conf.get_json(path))
    if isinstance(value, dict):  # per-mode endpoints: {"peer": [...], "router": [...]}
        value = value.get(json.loads(conf.get_json("mode")) or "peer")
    return list(value or [])


def prepare(args: argparse.Namespace) -> tuple:
    """Everything validated, nothing started: (config, RunOptions). Raises ConfigError."""
    config = load_config(args.config)
    if args.law is not None:
        if args.law not in LAWS:
            raise ConfigError("--law", f"expected one of {', '.join(LAWS)}", args.law)
        config = config.with_law(args.law)
    if args.on_breach is not None:
        config = config.with_runtime(on_breach=args.on_breach)
    duration = args.duration if args.duration is not None else config.duration_s
    log_path = resolve_log_path(config.logging_mcap, config.name, args.log)
    listen = list(args.listen) or list(config.runtime.listen)
    configured = args.zenoh_config is not None or "listen" in config.zenoh or "connect" in config.zenoh
    if args.no_spawn and not listen and not args.connect and not configured:
        raise ConfigError("--listen", "with --no-spawn the agents run elsewhere and need an endpoint to "
                                      "reach: give --listen tcp/0.0.0.0:7447 (agents --connect "
                                      "tcp/THIS_HOST:7447) or --connect tcp/ROUTER:7447")
    if args.no_spawn and args.agent_zenoh_config is not None:
        raise ConfigError("--agent-zenoh-config", "only for the agents fleet-controller spawns (not with --no-spawn)",
                          args.agent_zenoh_config)

    def build(listen: list[str]):
        conf = zenoh_config(listen=listen, connect=args.connect, extra=config.zenoh, config_file=args.zenoh_config)
        return apply_mode(conf, args.zenoh_mode)

    conf = build(listen)
    mode = json.loads(conf.get_json("mode"))
    if (not listen and not args.no_spawn and mode != "client" and args.zenoh_config is None
            and "listen" not in config.zenoh):
        with socket.socket() as s:  # a free loopback port for this run
            s.bind(("127.0.0.1", 0))
            conf = build([f"tcp/127.0.0.1:{s.getsockname()[1]}"])
    endpoints = _endpoints(conf, "listen/endpoints")
    connect = agent_file = None
    if not args.no_spawn:
        connect = _agent_connect(conf, mode, endpoints)
        agent_file = _agent_zenoh_config(args, config.robot_ids)
    options = RunOptions(duration_s=float(duration), log_path=log_path, zenoh_conf=conf,
                         agent_connect=connect, spawn=not args.no_spawn, law=args.law,
                         status=not args.quiet, verbose=not args.quiet, listen=tuple(endpoints),
                         robots_per_agent=args.robots_per_agent, live=_live_options(args, config.rate_hz),
                         agent_zenoh_config=agent_file, agent_zenoh_mode=None if args.no_spawn else mode)
    return config, options


def _agent_connect(conf, mode: str, listen: Sequence[str]) -> str:
    """Where spawned agents connect: the controller's first listen endpoint (on loopback for an
    any-address) or, for a client controller (which listens nowhere), its first connect endpoint
    (a router). Raises ConfigError when there is none."""
    if mode == "client":
        routers = _endpoints(conf, "connect/endpoints")
        if not routers:
            raise ConfigError("--connect", "a client controller's spawned agents connect where it connects; "
                                           "give --connect tcp/ROUTER:7447")
        return routers[0]
    if not listen:
        raise ConfigError("--listen", "spawned agents need an endpoint to connect to; give --listen "
                                      "or runtime.listen")
    return agent_endpoint(listen[0])


def _agent_zenoh_config(args: argparse.Namespace, robot_ids: Sequence[int]) -> str | None:
    """The Zenoh file spawned agents read: ``--agent-zenoh-config`` (``{id}``: one file per robot),
    else ``--zenoh-config``, else None. Every file is loaded once here, so a bad one is exit 2
    before anything starts."""
    if args.agent_zenoh_config is None:
        return None if args.zenoh_config is None else str(Path(args.zenoh_config).resolve())
    template = args.agent_zenoh_config
    if ID_FIELD in template and args.robots_per_agent > 1:
        raise ConfigError("--agent-zenoh-config", f"{ID_FIELD} names one robot's file: it needs one robot per "
                                                  "agent (--robots-per-agent 1)", template)
    for path in dict.fromkeys(agent_zenoh_file(template, rid) for rid in robot_ids):
        try:
            zenoh.Config.from_file(path)
        except (zenoh.ZError, OSError) as exc:
            raise ConfigError("--agent-zenoh-config", f"cannot load {path} ({zenoh_error_text(exc)})") from None
    return str(Path(template).resolve())


def _live_options(args: argparse.Namespace, rate_hz: float) -> LiveOptions | None:
    """``--live`` and ``--live-rate`` checked (ConfigError naming the flag), or None without --live."""
    if args.live is None:
        if args.live_rate is not None:
            raise ConfigError("--live-rate", "needs --live", str(args.live_rate))
        return None
    host, port = parse_live(args.live)
    if args.live_rate is not None and args.live_rate > rate_hz * (1 + 1e-9):
        raise ConfigError("--live-rate", f"at most the tick rate, rate_hz = {rate_hz:g} Hz", f"{args.live_rate:g}")
    return LiveOptions(host, port, args.live_rate)


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(PROG, build_parser(), _run, argv)


def _run(args: argparse.Namespace) -> int:
    config, options = prepare(args)  # everything checked before anything starts
    _, refused = set_niceness(config.runtime.nice)  # before any agent is spawned: they inherit it
    if refused and config.runtime.nice_given and not args.quiet:  # the log's metadata has it either way
        print(f"{PROG}: {refused}", file=sys.stderr, flush=True)
    if hasattr(signal, "SIGXFSZ"):  # a file size limit: the log's write fails with EFBIG (a log fault), no kill
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    with stop_on_signals(StopRequest(), STOP_SIGNALS) as stop:
        result = RealtimeRun(config, options, stop).run()
    report = result.summary is not None and not args.json and sys.stdout.isatty()
    if report:
        print_report(result.summary, log_path=result.log_path, summary_path=result.summary_path,
                     config_path=args.config, reason=result.reason, message=result.message)
    elif result.summary is not None:
        print(json.dumps(result.summary, indent=2), flush=True)
    if result.exit_code != 0:
        return fail(PROG, result.exit_code, result.message)
    if not args.quiet and not report:
        print(f"{PROG}: {_end_line(result)}", file=sys.stderr, flush=True)
    return result.exit_code


def _end_line(result) -> str:
    s = result.summary
    if s is None:
        return f"{result.message or 'no run'}; log {result.log_path}"
    broken = [k for k, v in s["violations"].items() if v]
    late = s.get("tick_lateness_s", {})
    p99 = late.get("p99")
    how = "ran" if result.reason == "completed" else f"stopped by {result.reason} after"
    return (f"{how} {s['duration_s']:.1f} s, {s['ticks']} ticks ({s['missed_ticks']} missed"
            + (f", lateness p99 {p99 * 1e3:.2f} ms" if p99 is not None else "") + "), "
            f"worst margin {s['worst_margin']:+.3f}, violations: {', '.join(broken) or 'none'}; "
            f"log {result.log_path}, summary {result.summary_path}")


if __name__ == "__main__":
    sys.exit(main())
