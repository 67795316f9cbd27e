"""``fleet-sim``: in-process runs with no network.

``--mode continuous``: the paper's ideal continuous-time closed loop (no
actuator limits, no link effects). ``--mode sampled``: the virtual-time run
of the same controller, agent-firmware and link-emulation code as the
real-time path, at ``rate_hz``. Writes ``DIR/summary.json`` and the paper's
figures; with several laws (``--law fixed_time_ppc,distance_baseline``) each
law's summary and figures go to ``DIR/<law>/``, ``DIR/summary.json`` is the
first law's, and the comparison figures (the paper's (a)/(b) panels) go to DIR. A sampled run
also writes its Foxglove view as ``run.mcap`` beside its summary (the topics of
``fleet-controller --live``: open it with ``configs/foxglove-layout.json``).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import pickle
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

from fleet.cli.common import OneLineParser, parse_list, positive_float, run_command
from fleet.config import BREACH_POLICIES, LAWS, FleetConfig, load_config
from fleet.errors import ConfigError, RuntimeFault
from fleet.log.foxglove import FleetView
from fleet.log.summary import Trajectory, json_ready, summarize
from fleet.log.viewfile import ViewFileProcess
from fleet.run.virtual import run_virtual
from fleet.worker import Worker

PROG = "fleet-sim"
#: The Foxglove view of a sampled run, in its output folder.
VIEW_FILE = "run.mcap"
MODES = ("continuous", "sampled")


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog=PROG,
        description="Run the formation in-process (no network): the paper's ideal continuous-time loop, "
        "or a virtual-time run of the real controller, firmware and link models.",
    )
    p.add_argument("--config", required=True, help="YAML configuration (see configs/)")
    p.add_argument("--law", help=f"law or comma-separated laws to run: {', '.join(LAWS)} (default: the config's)")
    p.add_argument("--mode", choices=MODES, default="continuous", help="continuous (ideal) or sampled (virtual time)")
    p.add_argument("--duration", type=positive_float("--duration"), help="run length [s] (default: duration_s)")
    p.add_argument("--out", help="output folder (default: out/{name}-{mode})")
    p.add_argument("--on-breach", choices=BREACH_POLICIES, default=None,
                   help="sampled mode: what a breach of a prescribed bound does (stop, hold, continue; "
                        "default: runtime.on_breach, else continue)")
    p.add_argument("--no-figures", action="store_true", help="write summary.json only")
    p.add_argument("--quiet", action="store_true", help="do not print the summary on stdout")
    return p


def simulate(config: FleetConfig, law: str, mode: str, duration: float | None,
             view_path: Path | None = None) -> tuple[dict, Trajectory]:
    """One run: its summary and trajectory; a sampled run writes its Foxglove view to
    ``view_path`` (:mod:`fleet.log.viewfile`) when given."""
    if mode == "continuous":
        from fleet.run.continuous import run_continuous  # scipy: only for this mode

        result = run_continuous(config.control, config.duration_s if duration is None else duration, law)
        if result.status != 0:
            raise RuntimeFault(f"integration failed: {result.message}")
        extra = {"nfev": result.nfev, "refine_s": result.refine_s}
        summary = summarize(config.control, config.name, law, mode, result.trajectory, result.compute_s, extra,
                            exact=result.exact)
        return summary, result.trajectory
    if view_path is None:
        run = run_virtual(config, law, duration)
        return run.summary(mode), run.trajectory
    meta = {"config_name": config.name, "fleet_id": config.fleet_id, "mode": mode, "law": law}
    try:
        with ViewFileProcess(FleetView.from_config(config), view_path, meta, config.source_text or None) as sink:
            run = run_virtual(config, law, duration, sink=sink)
    except OSError as exc:
        raise RuntimeFault(f"cannot write {view_path}: {exc.strerror or exc}") from None
    return run.summary(mode), run.trajectory


class FigureWorker:
    """fleet-sim's figures, drawn by a forked child (:class:`fleet.worker.Worker`: it has the
    configuration): it imports matplotlib (0.6 s) while the runs go and draws each run's figures
    as they are handed over; leaving the context waits for the last. Without fork (or
    ``enabled=False``: none) the figures are drawn in this process.

    Raises
    ------
    RuntimeFault
        On leaving: a figure could not be drawn or written (why, from the child).
    """

    def __init__(self, config: FleetConfig, enabled: bool = True) -> None:
        self.config = config
        self.enabled = bool(enabled)
        self._worker: Worker | None = None
        self._figures = None

    def __enter__(self) -> FigureWorker:
        if not self.enabled:
            return self
        if "fork" in multiprocessing.get_all_start_methods():
            self._worker = Worker(_draw_figures, (self.config,), "fleet-figures")
        else:
            from fleet.log import figures  # matplotlib: only when drawing

            self._figures = figures
        return self

    def run_figures(self, folder: Path, law: str, trajectory: Trajectory) -> None:
        self._job(("run", folder, law, trajectory))

    def comparison_figures(self, folder: Path, runs: dict[str, Trajectory]) -> None:
        self._job(("compare", folder, runs))

    def _job(self, job: tuple) -> None:
        if self._figures is not None:
            _draw(self._figures, self.config, job)
        elif self._worker is not None:
            try:
                self._worker.send(pickle.dumps(job, pickle.HIGHEST_PROTOCOL))
            except OSError:
                pass  # the child stopped: leaving the context says why

    def __exit__(self, *exc) -> None:
        if self._worker is None:
            return
        failure = self._worker.close()
        if failure is not None and exc[0] is None:
            raise RuntimeFault(f"figures: {failure}")


def _draw(figures, config: FleetConfig, job: tuple) -> None:
    if job[0] == "run":
        figures.write_run_figures(job[1], config.control, job[2], job[3])
    else:
        figures.write_comparison_figures(job[1], config.control, job[2])


def _draw_figures(jobs: Iterable[bytes], config: FleetConfig) -> None:
    """The child of :class:`FigureWorker`: matplotlib first, then each job as it comes."""
    from fleet.log import figures

    for job in jobs:
        _draw(figures, config, pickle.loads(job))


def _write_json(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_ready(obj), indent=2) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(PROG, build_parser(), _run, argv)


def _run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    if args.on_breach is not None:
        if args.mode != "sampled":
            raise ConfigError("--on-breach", "only a sampled run has a breach policy (--mode sampled)", args.on_breach)
        config = config.with_runtime(on_breach=args.on_breach)
    laws = parse_list(args.law, str, "--law") if args.law else [config.controller.law]
    for law in laws:
        if law not in LAWS:
            raise ConfigError("--law", f"expected one or more of {', '.join(LAWS)}", law)
    out = Path(args.out or f"out/{config.name}-{args.mode}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError("--out", f"cannot create the folder: {exc.strerror}", str(out)) from None
    runs: dict[str, Trajectory] = {}
    summaries = []
    with FigureWorker(config, enabled=not args.no_figures) as drawing:
        for law in laws:
            folder = out if len(laws) == 1 else out / law
            view = folder / VIEW_FILE if args.mode == "sampled" else None
            summary, trajectory = simulate(config, law, args.mode, args.duration, view)
            runs[law] = trajectory
            summaries.append(summary)
            _write_json(folder / "summary.json", summary)
            drawing.run_figures(folder, law, trajectory)
            print(f"{PROG}: {config.name} {law} {args.mode}: {_verdict(summary)} -> {folder}", file=sys.stderr)
        if len(laws) > 1:
            _write_json(out / "summary.json", summaries[0])
            drawing.comparison_figures(out, runs)
    if not args.quiet:
        print(json.dumps(json_ready(summaries[0] if len(laws) == 1 else {"runs": summaries}), indent=2))
    return 0


def _verdict(summary: dict) -> str:
    broken = [k for k, flag in summary["violations"].items() if flag] or ["none"]
    text = (f"compute {summary['compute_s']:.3f} s, max |final error| "
            f"{max(abs(e) for e in summary['final_error']):.2e} m, worst margin {summary['worst_margin']:.3f}, "
            f"violations: {', '.join(broken)}")
    if summary.get("over_budget"):
        p99 = summary["control_compute_s"]["p99"]
        text += f"; OVER BUDGET: controller compute p99 {p99 * 1e3:.1f} ms > half a period (the real loop would fall behind)"
    return text


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
