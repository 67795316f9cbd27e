"""``fleet-log``: read a recorded run.

::

    fleet-log info    LOG.mcap [--json]
    fleet-log summary LOG.mcap [--out FILE]
    fleet-log plot    LOG.mcap --out DIR
    fleet-log export  LOG.mcap --format json|csv|foxglove --out PATH

A truncated log (its writer was killed) is read as far as it goes; every subcommand says so on
stderr and still exits 0. Exit 2: bad usage, a missing file, a file that is not an MCAP log, or a
log without what the subcommand needs (one line on stderr). Exit 3: an output cannot be written.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import (
    BarColumn,
    DownloadColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from fleet.cli.common import OneLineParser, run_command
from fleet.errors import ConfigError, RuntimeFault, UsageError
from fleet.log.accounting import percentiles
from fleet.log.reader import (
    FleetLog,
    LogFileError,
    check_mcap,
    export_csv,
    export_json_mcap,
    info_dict,
    lateness_series,
    link_stats,
    read_log,
)
from fleet.log.viewfile import export_foxglove_mcap

PROG = "fleet-log"
#: Files larger than this get a progress bar while read (on a terminal) [B].
PROGRESS_MIN_BYTES = 4 * 1024 * 1024
#: Logs at least this large are read on two processes by default (a second process costs about
#: half a second to start: more than a small log's whole read) [B].
SPLIT_MIN_BYTES = 16 * 1024 * 1024
#: Exports of more messages than this get a progress bar (on a terminal).
PROGRESS_MIN_MESSAGES = 20_000


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog=PROG, description="Read a recorded fleet run (MCAP log).")
    parser.add_argument("--quiet", "-q", action="store_true", help="no progress bars")
    parser.add_argument("--jobs", "-j", type=int, choices=(1, 2), default=None,
                        help="processes that read a log for info and summary: 2 reads the link accounting "
                             "beside the rest (default: 2 for a summary where the machine has two cores)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="{info,summary,plot,export}")

    p = sub.add_parser("info", help="channels, message counts and rates, link statistics")
    p.add_argument("log", metavar="LOG", help="MCAP log file")
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")

    p = sub.add_parser("summary", help="the run's summary.json, computed from the log alone")
    p.add_argument("log", metavar="LOG")
    p.add_argument("--out", metavar="FILE", help="write the summary here (default: standard output)")

    p = sub.add_parser("plot", help="paper-style figures, link timeline and tick lateness (PNG)")
    p.add_argument("log", metavar="LOG")
    p.add_argument("--out", metavar="DIR", required=True, help="output folder")

    p = sub.add_parser("export", help="export to JSON-encoded MCAP, the Foxglove view (MCAP) or CSV files")
    p.add_argument("log", metavar="LOG")
    p.add_argument("--format", choices=("json", "csv", "foxglove"), required=True,
                   help="json: every channel as JSON; foxglove: the live view's topics (scene, errors and "
                        "bounds, links, log), for configs/foxglove-layout.json; csv: one file per channel")
    p.add_argument("--out", metavar="PATH", required=True, help="MCAP file (json, foxglove) or folder (csv)")
    return parser


# ---------------------------------------------------------------------- helpers


class _Usage(UsageError):
    """Bad usage or unusable input: exit 2."""


class _Fault(RuntimeFault):
    """An output cannot be written: exit 3."""


def _stderr() -> Console:
    return Console(stderr=True, highlight=False)


def _progress(total: int, what: str, quiet: bool, unit: str = "bytes"):
    """A rich progress bar on stderr for long jobs on a terminal, else a no-op context.

    ``unit``: ``"bytes"`` (a file read) or ``"messages"``.
    """
    console = _stderr()
    small = total < (PROGRESS_MIN_BYTES if unit == "bytes" else PROGRESS_MIN_MESSAGES)
    if quiet or small or not console.is_terminal:
        return _NoProgress()
    return _Bar(console, total, what, unit)


class _NoProgress:
    def __enter__(self) -> Callable[[int], None] | None:
        return None

    def __exit__(self, *exc) -> None:
        pass


class _Bar:
    def __init__(self, console: Console, total: int, what: str, unit: str) -> None:
        amount = DownloadColumn() if unit == "bytes" else MofNCompleteColumn()
        self.progress = Progress(TextColumn(what), BarColumn(), amount, TimeRemainingColumn(),
                                 console=console, transient=True)
        self.total = total

    def __enter__(self) -> Callable[[int], None]:
        self.progress.start()
        task = self.progress.add_task("", total=self.total)
        return lambda done: self.progress.update(task, completed=done)

    def __exit__(self, *exc) -> None:
        self.progress.stop()


def _read(path: str, quiet: bool, keep_messages: bool = True, summarise: bool = True,
          jobs: int | None = None) -> FleetLog:
    """Read the log in one pass; ``keep_messages=False`` (info, summary) in memory that does not
    grow with the log, on ``jobs`` processes (None: two for a large log's summary where there
    are two cores);
    ``summarise=False`` (info) without reducing the ground truth."""
    p = check_mcap(path)
    size = p.stat().st_size
    if jobs is None:  # info's rest is too light for a second process to pay (its start and its own scan)
        jobs = 2 if summarise and not keep_messages and len(os.sched_getaffinity(0)) >= 2 and size >= SPLIT_MIN_BYTES else 1
    with _progress(size, f"reading {p.name}", quiet) as cb:
        log = read_log(p, progress=cb, keep_messages=keep_messages, summarise=summarise, workers=jobs)
    if log.truncated:
        print(f"{PROG}: warning: {p} is truncated ({log.error}); read {log.message_count} messages "
              f"up to the last complete chunk", file=sys.stderr)
    return log


def _write_text(path: str, text: str) -> None:
    try:
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text)
    except OSError as exc:
        raise _Fault(f"cannot write {path}: {exc.strerror or exc}") from None


def _fmt(x: Any, scale: float = 1.0, digits: int = 1) -> str:
    if x is None:
        return "-"
    return f"{x * scale:.{digits}f}"


# ---------------------------------------------------------------------- subcommands


def cmd_info(args: argparse.Namespace) -> int:
    log = _read(args.log, args.quiet, keep_messages=False, summarise=False, jobs=args.jobs)
    info = info_dict(log, Path(args.log).stat().st_size)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    console = Console(highlight=False)
    if not console.is_terminal:  # a pipe or a file: do not squeeze the tables into 80 columns
        console = Console(highlight=False, width=140)
    head = Table.grid(padding=(0, 2))
    head.add_column(style="bold")
    head.add_column()
    run = info.get("run") or {}
    rows = [
        ("file", f"{info['file']} ({info['size_bytes']} B)"),
        ("status", "TRUNCATED: " + (info["truncation"] or "") if info["truncated"] else "complete"),
        ("config", str(info["config_name"] or "-")),
        ("software", str(info["software_version"] or "-")),
        ("mode / law", f"{info['mode']} / {run.get('law', '-')}"),
        ("fleet id", str(info["fleet_id"] or "-")),
        ("duration", f"{info['duration_s']:.3f} s of messages; run {_fmt(run.get('duration_s'), digits=3)} s"),
        ("messages", str(info["messages"])),
        ("attachments", ", ".join(info["attachments"]) or "-"),
    ]
    late = info.get("tick_lateness_s")
    if late:
        rows.append(("tick lateness", f"p50 {_fmt(late['p50'], 1e3, 2)} ms, p99 {_fmt(late['p99'], 1e3, 2)} ms, "
                                      f"max {_fmt(late['max'], 1e3, 2)} ms"))
    if info["config_error"]:
        rows.append(("config error", info["config_error"]))
    for k, v in rows:
        head.add_row(k, v)
    console.print(head)

    ch = Table(title="Channels", title_justify="left")
    for col, just in (("topic", "left"), ("encoding", "left"), ("schema", "left"), ("messages", "right"),
                      ("rate [Hz]", "right")):
        ch.add_column(col, justify=just)
    for c in info["channels"]:
        ch.add_row(c["topic"], c["encoding"], c["schema"] or "-", str(c["count"]), _fmt(c["rate_hz"], digits=2))
    console.print(ch)

    lk = Table(title="Command links per robot (from the log's timestamps)", title_justify="left")
    for col in ("robot", "sent", "delivered", "dropped", "unseen", "delay p50/p90/p99 ms",
                "stale/reord/dup", "wdog/estop", "states rx/sent", "state delay p50 ms"):
        lk.add_column(col, justify="left" if col == "robot" else "right")
    for rid, r in info["robots"].items():
        c, d, sd = r["commands"], r["delay_s"], r["state_delay_s"]
        lk.add_row(
            rid, str(c["sent"]),
            f"{c['delivered']} {_fmt(c['delivered_fraction'], 100)}%",
            f"{c['dropped']} {_fmt(c['dropped_fraction'], 100)}%",
            str(c["unseen"]),
            f"{_fmt(d['p50'], 1e3)}/{_fmt(d['p90'], 1e3)}/{_fmt(d['p99'], 1e3)}",
            f"{c['stale']}/{c['reordered']}/{c['duplicate']}",
            f"{r['watchdog_stops']}/{r['estops']}",
            f"{r['states']['received']}/{r['states']['reported']}", _fmt(sd["p50"], 1e3, 2),
        )
    console.print(lk)
    return 0


def _summary(log: FleetLog) -> dict:
    try:
        return log.summary()
    except (LogFileError, ConfigError) as exc:
        raise _Usage(str(exc)) from None


def cmd_summary(args: argparse.Namespace) -> int:
    log = _read(args.log, args.quiet, keep_messages=False, jobs=args.jobs)
    text = json.dumps(_summary(log), indent=2) + "\n"
    if args.out:
        _write_text(args.out, text)
    else:
        sys.stdout.write(text)
    return 0


def _figures():
    """fleet.log.figures, imported when a command draws (matplotlib takes most of a second to
    import; ``info`` and ``summary`` never need it). It selects the Agg backend."""
    from fleet.log import figures

    return figures


def cmd_plot(args: argparse.Namespace) -> int:
    figures = _figures()
    log = _read(args.log, args.quiet)
    out = Path(args.out)
    try:
        config = log.require_config()
        window = log.window()
        traj = log.trajectory(window)
    except (LogFileError, ConfigError) as exc:
        raise _Usage(str(exc)) from None
    try:
        written = figures.write_run_figures(out, config.control, window.law, traj)
        written.append(link_timeline(out / "link_timeline.png", log, window.t0))
        late = tick_lateness(out / "tick_lateness.png", log, window.t0)
        if late is not None:
            written.append(late)
    except OSError as exc:
        raise _Fault(f"cannot write figures to {out}: {exc.strerror or exc}") from None
    for p in written:
        print(p)
    return 0


def link_timeline(path: Path, log: FleetLog, t0: float) -> Path:
    """Per robot: command delay [ms] over run time, with drops, stale commands and watchdog stops."""
    figures = _figures()
    stats = link_stats(log)
    n = max(len(stats), 1)
    fig, axes = figures.plt.subplots(n, 1, figsize=(8.0, 1.9 * n + 0.7), sharex=True, squeeze=False,
                             constrained_layout=True)
    for ax, (rid, st) in zip(axes[:, 0], stats.items()):
        s = st.delivered_series
        if s.size:
            ax.plot(s[:, 0] - t0, s[:, 1] * 1e3, ".", markersize=2.5, color="tab:blue", label="delivered: delay")
        ymax = max(float(s[:, 1].max() * 1e3) if s.size else 1.0, 1.0)
        for times, marker, color, label in ((st.dropped_times, "x", "tab:red", "dropped"),
                                            (st.stale_times, "v", "tab:orange", "stale"),
                                            (st.watchdog_times, "s", "k", "watchdog stop")):
            if times.size:
                ax.plot(times - t0, np.full(times.size, -0.06 * ymax), marker, color=color, markersize=4,
                        linestyle="none", label=label)
        ax.set_ylim(-0.12 * ymax, 1.1 * ymax)
        ax.set_ylabel(f"robot {rid}\ndelay [ms]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
        ax.set_title(f"robot {rid}: {st.delivered}/{st.sent} delivered, {st.dropped} dropped, "
                     f"p99 {_fmt(st.delay.get('p99'), 1e3)} ms", fontsize=8)
    axes[-1, 0].set_xlabel("run time [s] (command send time)")
    fig.suptitle("Command link timeline", fontsize=10)
    fig.savefig(path, dpi=120)
    figures.plt.close(fig)
    return path


def tick_lateness(path: Path, log: FleetLog, t0: float) -> Path | None:
    """The controller's tick lateness [ms] over run time; None when the log has none."""
    figures = _figures()
    t, late = lateness_series(log)
    if t.size == 0:
        return None
    fig, ax = figures.plt.subplots(figsize=(8.0, 2.8), constrained_layout=True)
    ax.plot(t - t0, late * 1e3, linewidth=0.8, color="tab:purple")
    ax.set_xlabel("run time [s]")
    ax.set_ylabel("tick lateness [ms]")
    ax.grid(True, alpha=0.3)
    q = percentiles(late)
    ax.set_title(f"Controller tick lateness: p50 {q['p50'] * 1e3:.2f} ms, "
                 f"p99 {q['p99'] * 1e3:.2f} ms, max {q['max'] * 1e3:.2f} ms", fontsize=9)
    fig.savefig(path, dpi=120)
    figures.plt.close(fig)
    return path


def cmd_export(args: argparse.Namespace) -> int:
    log = _read(args.log, args.quiet)
    out = Path(args.out)
    if out.resolve() == Path(args.log).resolve():
        raise _Usage(f"--out {out} is the input log itself")
    total = len(log.messages)
    try:
        with _progress(total, "exporting", args.quiet, unit="messages") as scaled:
            if args.format in ("json", "foxglove"):
                if out.is_dir():
                    raise _Usage(f"--out {out} is a folder; {args.format} export writes one MCAP file")
                if args.format == "json":
                    counts = export_json_mcap(log, out, progress=scaled)
                else:
                    counts = _export_view(log, out)
                print(f"{out}: {sum(counts.values())} messages on {len(counts)} channels")
            else:
                if out.exists() and not out.is_dir():
                    raise _Usage(f"--out {out} is a file; csv export writes a folder")
                files = export_csv(log, out, progress=scaled)
                print(f"{out}: {len(files)} files")
    except OSError as exc:
        raise _Fault(f"cannot write {out}: {exc.strerror or exc}") from None
    return 0


def _export_view(log: FleetLog, out: Path) -> dict[str, int]:
    try:
        return export_foxglove_mcap(log, out)
    except (LogFileError, ConfigError) as exc:
        raise _Usage(str(exc)) from None


COMMANDS = {"info": cmd_info, "summary": cmd_summary, "plot": cmd_plot, "export": cmd_export}


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(PROG, build_parser(), lambda args: COMMANDS[args.command](args), argv)


if __name__ == "__main__":
    sys.exit(main())
