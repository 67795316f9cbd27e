"""Robustness sweeps over link conditions (``fleet-stress``; ../shared/CONTRACTS.md sections 1, 5).

A sweep runs every condition of a grid -- law x jitter x loss x latency x seed -- and reduces
each run to one row of a table; :func:`aggregate` and :func:`frontier` reduce the table to
cells (one per condition, over seeds) and to the largest latency each law holds its bounds at.

What one condition means
------------------------
latency_ms
    The mean one-way delay, applied to both the downlink (controller -> robot) and the uplink
    (robot -> controller) of every robot.
jitter_ms
    The standard deviation of that delay (``normal`` distribution truncated at 0, see
    :mod:`emulator.link`). **Default 0**: the delay is constant, so latency is the one
    controlled variable; ``--jitter-ms`` makes jitter a grid dimension of its own. With
    ``--profile`` the default is the profile's jitter instead.
loss
    The loss probability on both directions. ``random`` loss by default; with ``burst`` (the
    mean burst length L, in packets) the loss is Gilbert-Elliott with ``r = 1/L`` and ``loss``
    its long-run rate (``p`` derived from it; no loss in the good state, total loss in the bad).
seed
    Run k of a condition uses ``network.seed = k`` (k = 0 .. seeds-1): the same seed gives
    the same run, in any process and in any order.
phase
    Where each robot's report cycle falls relative to the controller's ticks. ``random``
    (default): every agent starts at its own offset, uniform in one report period, and the
    controller starts its schedule a further offset, uniform in one tick period, after it
    holds every robot's first state -- both drawn from the seed -- so a state waits anywhere
    between 0 and one period for the tick that uses it, as in a real-time run (whose phases
    are whatever the processes' start-up made them). ``aligned``: every report lands exactly
    on a tick (``fleet-sim --mode sampled``): the best case, which can overstate the latency
    a law tolerates by up to a report period.
profile
    Optional built-in link profile (:data:`emulator.link.PROFILES`) the link starts from: its
    delay distribution, loss model and duplication stay; latency, loss (and jitter, when
    given) replace its numbers.

The configuration's own ``network`` block (including per-robot overrides) is replaced as a
whole by the condition's; everything else in the configuration is kept.

Laws
----
:func:`law_variant` maps the name in the ``law`` column to a :class:`LawVariant`: the base
law the controller runs plus an optional change to the configuration. The laws of
:data:`fleet.config.LAWS` are their own variants; ``fixed_time_ppc+compensation`` is the
paper's law with ``controller.latency_compensation`` switched on
(:func:`fleet.control.compensation.compensation_overrides`). More variants plug in with
:func:`register_law` (at import of a module this one imports, so pool workers know them too).

Executors
---------
:func:`run_sweep` submits every condition to an executor (``submit(run_task, task)`` returning
a ``concurrent.futures.Future``) and collects the rows in one loop, whatever runs them: one
thread of this process (``--jobs 1``), a ``ProcessPoolExecutor`` (``--jobs N``), or a Dask
distributed cluster (``--scheduler``, :mod:`fleet.run.cluster`). A :class:`Task` carries the
configuration's text (:class:`ConfigSource`), not its path, so a worker needs only this package.

Determinism
-----------
A row depends only on the condition (and the configuration and duration): rows come back in
grid order whatever the executor and the number of its workers, and ``results.json`` is
byte-identical between two sweeps of the same grid apart from the timing columns
(``compute_s``, ``control_compute_p99_ms``, ``over_budget``). So a sweep interrupted (Ctrl-C:
``partial``) can be resumed (:func:`load_resume`): the rows it has are kept, the others run, and
the result is the one an uninterrupted sweep gives. :meth:`Sweep.identity` and
:func:`config_hash` say when two sweeps' rows are interchangeable.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import hashlib
import io
import json
import math
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from emulator.link import NetworkParams
from emulator.seeding import REPORT_PHASE, make_rng
from fleet.config import LAWS, FleetConfig, load_config_text, parse_config, read_config_text
from fleet.control.compensation import compensation_overrides
from fleet.errors import ConfigError, RuntimeFault, UsageError
from fleet.log.accounting import percentiles
from fleet.log.digest import RunDigest
from fleet.log.layout import summary_path_for
from fleet.log.reader import FleetLog
from fleet.log.recorder import read_messages
from fleet.log.summary import json_ready
from fleet.run.virtual import MODE_SAMPLED, run_virtual

__all__ = [
    "VIOLATION_KEYS",
    "PHASES",
    "COLUMNS",
    "LawVariant",
    "register_law",
    "law_variant",
    "available_laws",
    "Condition",
    "Sweep",
    "SweepResult",
    "ConfigSource",
    "Task",
    "Backend",
    "local_backend",
    "network_block",
    "run_condition",
    "run_realtime_condition",
    "run_task",
    "run_sweep",
    "config_hash",
    "load_resume",
    "aggregate",
    "frontier",
    "finding",
    "write_csv",
    "write_json",
    "write_figures",
    "write_report",
    "write_outputs",
    "MODE_VIRTUAL",
    "MODE_REALTIME",
]

VIOLATION_KEYS = ("ppc", "collision", "connectivity", "angle")
PHASES = ("random", "aligned")
MODE_VIRTUAL = MODE_SAMPLED  # the summary's name for a virtual-time run
MODE_REALTIME = "realtime"

#: Columns of results.csv, in order (CONTRACTS.md section 5 and more). Units in the names.
COLUMNS = (
    "law", "mode", "latency_ms", "jitter_ms", "loss", "burst", "profile", "phase", "seed", "duration_s",
    "violation_ppc", "violation_collision", "violation_connectivity", "violation_angle",
    "violation_any", "worst_margin", "settling_time_s", "final_error_max", "max_abs_error",
    "delivery_ratio", "delay_p50_ms", "delay_p90_ms", "delay_p99_ms", "saturated_fraction",
    "control_compute_p99_ms", "over_budget", "compute_s", "fault",
)
_BOOL_COLUMNS = frozenset(c for c in COLUMNS if c.startswith("violation_"))

# ------------------------------------------------------------------ laws


@dataclass(frozen=True)
class LawVariant:
    """A law as the ``law`` column names it.

    name : the column's value. base : the law of :data:`fleet.config.LAWS` the controller runs
    (``--law`` of fleet-controller). overrides : optional ``raw config mapping -> top-level keys
    to replace`` (e.g. a ``controller`` block that switches compensation on); must be a
    module-level function so worker processes can use it.
    """

    name: str
    base: str
    overrides: Callable[[Mapping[str, Any]], dict[str, Any]] | None = None

    def config_overrides(self, raw: Mapping[str, Any]) -> dict[str, Any]:
        return dict(self.overrides(raw)) if self.overrides else {}


_LAWS: dict[str, LawVariant] = {name: LawVariant(name, name) for name in LAWS}
_LAWS["fixed_time_ppc+compensation"] = LawVariant("fixed_time_ppc+compensation", "fixed_time_ppc",
                                                  compensation_overrides)


def register_law(variant: LawVariant) -> None:
    """Make ``variant`` available under its name."""
    if variant.base not in LAWS:
        raise ValueError(f"{variant.name}: base law {variant.base!r} is not one of {LAWS}")
    _LAWS[variant.name] = variant


def available_laws() -> tuple[str, ...]:
    return tuple(_LAWS)


def law_variant(name: str) -> LawVariant:
    """The variant called ``name``; ConfigError (field ``--law``) if there is none."""
    if name in _LAWS:
        return _LAWS[name]
    raise ConfigError("--law", f"expected one or more of {', '.join(_LAWS)}", name)


# ------------------------------------------------------------------ conditions


def network_block(latency_ms: float, loss: float, seed: int, jitter_ms: float | None = 0.0,
                  burst: float | None = None, profile: str | None = None) -> dict[str, Any]:
    """The ``network`` configuration block of one condition (see the module docstring).

    ``jitter_ms`` None keeps the profile's jitter (0 without a profile).
    """
    link: dict[str, Any] = {"delay_ms": float(latency_ms), "loss": float(loss)}
    if jitter_ms is not None:
        link["jitter_ms"] = float(jitter_ms)
    elif profile is None:
        link["jitter_ms"] = 0.0
    if burst is not None:
        link["loss_model"] = "gilbert_elliott"
        link["r"] = 1.0 / float(burst)
    block: dict[str, Any] = {"downlink": dict(link), "uplink": dict(link), "seed": int(seed)}
    if profile is not None:
        block["profile"] = profile
    return block


@dataclass(frozen=True)
class Condition:
    """One run of a sweep: law name, link parameters (ms, probability), seed, profile."""

    law: str
    latency_ms: float
    loss: float
    seed: int
    jitter_ms: float | None = 0.0
    burst: float | None = None
    profile: str | None = None
    phase: str = "random"

    def __post_init__(self) -> None:
        for name in ("latency_ms", "loss", "jitter_ms", "burst"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, float(value))

    def network(self) -> dict[str, Any]:
        return network_block(self.latency_ms, self.loss, self.seed, self.jitter_ms, self.burst, self.profile)

    @property
    def name(self) -> str:
        """A file-name-safe label, unique within a sweep."""
        jit = "" if self.jitter_ms in (None, 0.0) else f"-jit{self.jitter_ms:g}"
        return f"{self.law.replace('+', '_')}-lat{self.latency_ms:g}-loss{self.loss:g}{jit}-seed{self.seed}"

    def overrides(self, raw: Mapping[str, Any]) -> dict[str, Any]:
        """Top-level configuration keys this condition replaces."""
        return {"network": self.network(), **law_variant(self.law).config_overrides(raw)}

    def phases(self, config: FleetConfig) -> tuple[dict[int, float], float | None]:
        """Virtual-time phases: (agent start per robot id [s], controller start delay [s]).

        ``random``: uniform in one report period per robot (stream ``(seed, id, REPORT_PHASE)``)
        and uniform in one tick period for the controller (stream ``(seed, 0, REPORT_PHASE)``).
        ``aligned``: every agent starts at 0 and the controller uses its own start rule
        (``controller.START_PHASE``): the plain ``fleet-sim --mode sampled`` run.
        """
        if self.phase == "aligned":
            return {}, None
        period = config.robot_model.report_period_s
        starts = {rid: float(make_rng(self.seed, rid, REPORT_PHASE).random()) * period for rid in config.robot_ids}
        delay = float(make_rng(self.seed, 0, REPORT_PHASE).random()) / config.rate_hz
        return starts, delay


@dataclass(frozen=True)
class ConfigSource:
    """A configuration as it travels with a task: its YAML text, and the path it was read from.

    The path only names the configuration in messages; a worker never opens it (a worker on
    another host may not have the file), it parses ``text`` (once per process, :meth:`load`).
    """

    text: str = field(repr=False)
    path: str = ""

    @classmethod
    def read(cls, path: str | Path) -> ConfigSource:
        """The file's text; ConfigError (naming the path) if it cannot be read."""
        return cls(read_config_text(path), str(path))

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode("utf-8")).hexdigest()

    def load(self) -> FleetConfig:
        """The validated configuration; ConfigError naming the field."""
        return _parsed(self.text, self.path)


@lru_cache(maxsize=8)
def _parsed(text: str, path: str) -> FleetConfig:
    """Parse once per process: a pool or cluster worker runs many conditions of one configuration."""
    return load_config_text(text, path)


def _source(config: ConfigSource | str | Path) -> ConfigSource:
    return config if isinstance(config, ConfigSource) else ConfigSource.read(config)


@lru_cache(maxsize=8)
def _load(path: str) -> FleetConfig:
    return ConfigSource.read(path).load()


def _flag_for(path: str) -> str:
    leaf = path.rsplit(".", 1)[-1]
    return {"delay_ms": "--latency-ms", "jitter_ms": "--jitter-ms", "loss": "--loss", "r": "--burst",
            "p": "--loss", "profile": "--profile", "distribution": "--profile"}.get(leaf, path)


@dataclass(frozen=True)
class Sweep:
    """A grid of conditions and how to run it.

    Grid values are sorted and de-duplicated. Raises ConfigError (naming the flag) on a
    negative or non-finite latency or jitter, a loss outside [0, 1], an empty list, fewer
    than one seed, a burst length below 1 packet, or an unknown law.
    """

    config_path: str
    laws: tuple[str, ...]
    latencies_ms: tuple[float, ...]
    losses: tuple[float, ...]
    seeds: int = 3
    jitters_ms: tuple[float | None, ...] = (None,)
    burst: float | None = None
    profile: str | None = None
    duration_s: float | None = None
    realtime: bool = False
    phase: str = "random"

    def __post_init__(self) -> None:
        def numbers(values: Iterable[float], flag: str, lo: float, hi: float = math.inf) -> tuple[float, ...]:
            out = []
            for v in values:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ConfigError(flag, "expected finite numbers", v)
                if not lo <= v <= hi:
                    where = f"in [{lo:g}, {hi:g}]" if math.isfinite(hi) else f">= {lo:g}"
                    raise ConfigError(flag, f"every value must be {where}", v)
                out.append(float(v))
            if not out:
                raise ConfigError(flag, "expected at least one value")
            return tuple(sorted(set(out)))

        object.__setattr__(self, "latencies_ms", numbers(self.latencies_ms, "--latency-ms", 0.0))
        object.__setattr__(self, "losses", numbers(self.losses, "--loss", 0.0, 1.0))
        jit = tuple(self.jitters_ms)
        if jit != (None,):
            jit = numbers(jit, "--jitter-ms", 0.0)
        object.__setattr__(self, "jitters_ms", jit)
        if not self.laws:
            raise ConfigError("--law", "expected at least one law")
        laws = tuple(dict.fromkeys(self.laws))
        for name in laws:
            law_variant(name)
        object.__setattr__(self, "laws", laws)
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise ConfigError("--seeds", "expected a positive integer", self.seeds)
        if self.burst is not None and not (math.isfinite(self.burst) and self.burst >= 1.0):
            raise ConfigError("--burst", "expected a mean burst length of at least 1 packet", self.burst)
        if self.phase not in PHASES:
            raise ConfigError("--phase", f"expected one of {', '.join(PHASES)}", self.phase)
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError("--duration", "expected a positive number of seconds", self.duration_s)

    def conditions(self) -> list[Condition]:
        """Every run, in table order: law, jitter, loss, latency, seed."""
        return [Condition(law, lat, loss, seed, jit, self.burst, self.profile, self.phase)
                for law in self.laws for jit in self.jitters_ms for loss in self.losses
                for lat in self.latencies_ms for seed in range(self.seeds)]

    def check(self, source: ConfigSource | None = None) -> FleetConfig:
        """Validate the configuration and every link of the grid before anything runs.

        ``source``: the configuration's text (default: read ``config_path``). Returns the
        loaded configuration; raises ConfigError naming the flag (or the configuration field)
        at fault.
        """
        config = (source or ConfigSource.read(self.config_path)).load()
        seen = set()
        for cond in self.conditions():
            key = (cond.latency_ms, cond.loss, cond.jitter_ms)
            if key in seen:
                continue
            seen.add(key)
            try:
                NetworkParams.from_config(cond.network())
            except ConfigError as exc:
                what = f"latency {cond.latency_ms:g} ms, loss {cond.loss:g}"
                if cond.burst is not None:
                    what += f", burst {cond.burst:g}"
                raise ConfigError(_flag_for(exc.path), f"{what} gives an invalid link: {exc}") from None
        for law in self.laws:  # each variant's full configuration, once
            first = replace(self.conditions()[0], law=law)
            config.with_overrides(**first.overrides(config.raw))
        return config

    def identity(self, source: ConfigSource) -> dict[str, Any]:
        """What every row of this sweep depends on besides its own condition: the configuration
        text (its sha256) and every option that changes a run (mode, laws, duration, phase,
        profile, burst, jitters). Latencies, losses and seeds only add or remove conditions, so a
        resumed sweep may extend them. :func:`config_hash` hashes it."""
        duration = source.load().duration_s if self.duration_s is None else float(self.duration_s)
        return {"config_sha256": source.sha256, "mode": MODE_REALTIME if self.realtime else MODE_VIRTUAL,
                "laws": list(self.laws), "duration_s": duration, "phase": self.phase, "profile": self.profile,
                "burst": self.burst, "jitters_ms": list(self.jitters_ms)}


def config_hash(identity: Mapping[str, Any]) -> str:
    """The sha256 of a sweep's :meth:`Sweep.identity` (canonical JSON): equal hashes, interchangeable rows."""
    return hashlib.sha256(json.dumps(json_ready(dict(identity)), sort_keys=True).encode()).hexdigest()


# ------------------------------------------------------------------ one run


def _row(cond: Condition, mode: str, duration_s: float, summary: Mapping[str, Any] | None,
         digest: RunDigest | None, compute_s: float, jitter_ms: float, fault: str = "") -> dict[str, Any]:
    """One row of the table: the condition, the verdicts of its summary and what its digest
    measured (the same reductions in both modes)."""
    row: dict[str, Any] = {
        "law": cond.law, "mode": mode, "latency_ms": cond.latency_ms, "jitter_ms": jitter_ms,
        "loss": cond.loss, "burst": cond.burst, "profile": cond.profile,
        "phase": None if mode == MODE_REALTIME else cond.phase, "seed": cond.seed, "duration_s": duration_s,
    }
    if summary is None:  # the run never started: no verdicts
        row.update({f"violation_{k}": None for k in (*VIOLATION_KEYS, "any")})
        row.update(worst_margin=None, settling_time_s=None, final_error_max=None, max_abs_error=None)
    else:
        v = summary["violations"]
        # None: a bound the law does not have (the baseline's angle envelope), not a verdict
        row.update({f"violation_{k}": None if v[k] is None else bool(v[k]) for k in VIOLATION_KEYS})
        row["violation_any"] = any(bool(v[k]) for k in VIOLATION_KEYS)
        row["worst_margin"] = summary["worst_margin"]
        row["settling_time_s"] = summary["settling_time_s"]
        row["final_error_max"] = max(abs(e) for e in summary["final_error"])
        row["max_abs_error"] = max(max(abs(e) for e in summary["max_error"]),
                                   max(abs(e) for e in summary["min_error"]))
    delays = np.empty(0)
    if digest is not None:
        delays = 1e3 * np.concatenate([np.asarray(a.path_delays.values, float) for a in digest.links.values()])
    p99 = digest.control_compute()["p99"] if digest is not None else None
    q = {k: None if v is None else round(v, 6) for k, v in percentiles(delays, (50, 90, 99)).items()}  # to the ns
    row.update(
        delivery_ratio=digest.delivery_ratio if digest is not None else None,
        delay_p50_ms=q["p50"], delay_p90_ms=q["p90"], delay_p99_ms=q["p99"],
        saturated_fraction=digest.saturated_fraction if digest is not None else None,
        control_compute_p99_ms=None if p99 is None else 1e3 * p99,
        over_budget=None if summary is None else bool(summary.get("over_budget")),
        compute_s=compute_s, fault=fault,
    )
    return json_ready(row)


def _stress_info(cond: Condition, jitter_ms: float, **more: Any) -> dict[str, Any]:
    return {"law": cond.law, "latency_ms": cond.latency_ms, "jitter_ms": jitter_ms, "loss": cond.loss,
            "burst": cond.burst, "profile": cond.profile, "seed": cond.seed, **more}


def run_condition(config: ConfigSource | str | Path, cond: Condition, duration_s: float | None = None
                  ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """One condition in virtual time: ``(row, summary)`` (summary None if the run never started).

    ``config``: the configuration's text (:class:`ConfigSource`, what a task carries) or a
    path to read it from. It is parsed here (once per process) and re-validated with the
    condition's overrides, so this is what a worker runs. A run whose controller never starts
    (no state from some robot within ``runtime.startup_timeout_s``) is a row with ``fault``
    set and no verdicts.
    """
    base = _source(config).load()
    config = base.with_overrides(**cond.overrides(base.raw))
    variant = law_variant(cond.law)
    duration = config.duration_s if duration_s is None else float(duration_s)
    jitter = config.network.downlink.jitter_ms
    starts, delay = cond.phases(config)
    try:
        run = run_virtual(config, variant.base, duration, agent_start_s=starts, start_delay_s=delay,
                          keep_trajectory=False)
    except RuntimeFault as exc:
        return _row(cond, MODE_VIRTUAL, duration, None, None, 0.0, jitter, str(exc)), None
    summary = run.summary(MODE_VIRTUAL)
    summary["law"] = cond.law
    summary["stress"] = _stress_info(cond, jitter, phase=cond.phase, start_delay_s=delay,
                                     agent_start_s={str(k): v for k, v in starts.items()})
    row = _row(cond, MODE_VIRTUAL, duration, summary, run.digest, run.compute_s, jitter)
    return row, json_ready(summary)


@dataclass(frozen=True)
class Task:
    """One condition as submitted to an executor, with everything its worker needs.

    config : the configuration's text (it travels with the task; no shared disk needed).
    cond : the condition. duration_s : run length [s] (None: the configuration's).
    realtime, workdir : a real-time run (the fleet-controller process on this host), whose
    configuration and log go to ``workdir``.
    """

    config: ConfigSource
    cond: Condition
    duration_s: float | None = None
    realtime: bool = False
    workdir: str | None = None


def run_task(task: Task) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """What every executor runs: ``(row, summary)`` of one condition."""
    if task.realtime:
        if task.workdir is None:
            raise ValueError("a real-time run needs a workdir for its configuration and log")
        return run_realtime_condition(task.config, task.cond, task.duration_s, Path(task.workdir))
    return run_condition(task.config, task.cond, task.duration_s)


def _fault_row(task: Task, exc: BaseException) -> dict[str, Any]:
    """The row of a condition whose task raised (or whose worker could not return it)."""
    base = task.config.load()
    config = base.with_overrides(**task.cond.overrides(base.raw))
    duration = config.duration_s if task.duration_s is None else float(task.duration_s)
    text = (str(exc).strip().splitlines() or [""])[0]
    fault = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return _row(task.cond, MODE_REALTIME if task.realtime else MODE_VIRTUAL, duration, None, None, 0.0,
                config.network.downlink.jitter_ms, fault)


# ------------------------------------------------------------------ one run in real time

_REPO = Path(__file__).resolve().parents[2]
#: Seconds a real-time run may take beyond its duration and start-up timeout before it is killed.
REALTIME_GRACE_S = 60.0


def run_realtime_condition(config: ConfigSource | str | Path, cond: Condition, duration_s: float | None, workdir: Path,
                           fleet_id: str | None = None) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """One condition in real time: the ``fleet-controller`` process (which spawns its agents).

    Writes ``workdir/NAME.yaml`` (the configuration with the condition's network block, a
    fleet id of its own, so concurrent sweeps never interact), the run's ``NAME.mcap`` log
    and the controller's ``NAME.summary.json`` beside it. Returns ``(row, summary)``; a run
    that exits 3 (e.g. no state from a robot in time) is a row with ``fault`` set.

    Raises
    ------
    ConfigError
        The controller rejected the configuration (exit 2).
    RuntimeFault
        The controller did not end within duration + start-up timeout + REALTIME_GRACE_S, or
        it was stopped early by a signal (a Ctrl-C reaches it too): not a result.
    """
    source = _source(config)
    base = source.load()
    raw = {**dict(base.raw), **cond.overrides(base.raw)}
    raw["fleet_id"] = fleet_id or f"stress{os.getpid()}{time.monotonic_ns() % 10**9}"
    # a sweep measures the damage: fleet-controller's own default (stop at the first breach) only when asked
    raw["runtime"] = {"on_breach": "continue", **dict(raw.get("runtime") or {})}
    config = parse_config(raw, "", source.path)
    variant = law_variant(cond.law)
    duration = config.duration_s if duration_s is None else float(duration_s)
    workdir = Path(workdir).resolve()  # the controller runs in it: every path absolute
    workdir.mkdir(parents=True, exist_ok=True)
    cfg_path = workdir / f"{cond.name}.yaml"
    cfg_path.write_text(yaml.safe_dump(raw, sort_keys=False))
    log_path = workdir / f"{cond.name}.mcap"
    cmd = [sys.executable, "-m", "fleet.cli.controller", "--config", str(cfg_path), "--duration", repr(duration),
           "--log", str(log_path), "--quiet", "--law", variant.base]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(_REPO), *filter(None, [env.get("PYTHONPATH")])])
    timeout = duration + config.runtime.startup_timeout_s + REALTIME_GRACE_S
    try:
        proc = subprocess.run(cmd, check=False, stdin=subprocess.DEVNULL, capture_output=True, text=True, env=env,
                              timeout=timeout, cwd=workdir)
    except subprocess.TimeoutExpired:
        raise RuntimeFault(f"{cond.name}: fleet-controller did not end within {timeout:g} s") from None
    last = (proc.stderr.strip().splitlines() or [""])[-1]
    jitter = config.network.downlink.jitter_ms
    if proc.returncode == 2:
        raise ConfigError(str(cfg_path), f"fleet-controller rejected the run: {last}")
    if proc.returncode != 0:
        fault = f"fleet-controller exit {proc.returncode}: {last}"
        return _row(cond, MODE_REALTIME, duration, None, None, 0.0, jitter, fault), None
    log = FleetLog(read_messages(log_path))
    summary = log.summary()
    if str(summary.get("stopped_by") or "").startswith("SIG"):
        raise RuntimeFault(f"{cond.name}: fleet-controller was stopped by {summary['stopped_by']} before its end")
    summary["law"] = cond.law
    summary["stress"] = _stress_info(cond, jitter)
    summary_path_for(log_path).write_text(json.dumps(json_ready(summary), indent=2) + "\n")
    row = _row(cond, MODE_REALTIME, duration, summary, log.digest(), float(summary.get("compute_s") or 0.0), jitter)
    return row, summary


# ------------------------------------------------------------------ the sweep


@dataclass
class SweepResult:
    """The runs of a sweep that finished, in grid order, and how the sweep went.

    rows, summaries, conditions : one entry per finished run, aligned (a summary is None for a
    run that never started, and for a row reused from an earlier sweep). total : runs in the
    grid. partial : some did not finish (``stopped_by`` a signal, or ``fault``: the executor
    broke). reused : rows taken from an earlier sweep (``--resume``). wall_s : this call's wall
    time [s]; jobs : runs at a time; executor : what ran them. identity : the sweep's
    :meth:`Sweep.identity` (what ``--resume`` checks).
    """

    sweep: Sweep
    rows: list[dict[str, Any]]
    summaries: list[dict[str, Any] | None]
    wall_s: float
    jobs: int
    conditions: list[Condition] = field(default_factory=list)
    total: int = 0
    partial: bool = False
    reused: int = 0
    executor: str = ""
    stopped_by: str = ""
    fault: str = ""
    identity: dict[str, Any] = field(default_factory=dict)

    @property
    def ran(self) -> int:
        """Runs finished by this call (not reused)."""
        return len(self.rows) - self.reused


@dataclass(frozen=True)
class Backend:
    """Where conditions run: an executor (``submit(run_task, task)`` returns a
    ``concurrent.futures.Future``), what to call it in the report, and how many runs it runs at
    once. The local pool, the in-process serial run and a Dask cluster (:mod:`fleet.run.cluster`)
    are all one of these."""

    executor: cf.Executor
    name: str
    slots: int


def _pool_context():
    try:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["fleet.run.stress"])  # workers fork from a process with it imported
        return ctx
    except ValueError:  # pragma: no cover - no forkserver on this platform
        return multiprocessing.get_context("spawn")


def _ignore_interrupt() -> None:
    """Pool workers leave Ctrl-C (sent to the whole process group) to the sweep, which cancels
    what has not started and keeps what its workers finish."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def local_backend(jobs: int) -> Iterator[Backend]:
    """``jobs`` worker processes (``concurrent.futures.ProcessPoolExecutor``), or for ``jobs <= 1``
    one run after the other on one thread of this process. Shut down on exit (runs in progress
    end first)."""
    if jobs <= 1:
        executor: cf.Executor = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="fleet-stress")
        backend = Backend(executor, "1 job (in this process)", 1)
    else:
        executor = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=_pool_context(), initializer=_ignore_interrupt)
        backend = Backend(executor, f"{jobs} worker processes", jobs)
    try:
        yield backend
    finally:
        executor.shutdown(wait=True, cancel_futures=True)


#: Seconds between two looks at the stop flag while runs are in progress.
POLL_S = 0.2


def run_sweep(sweep: Sweep, jobs: int = 1, on_done: Callable[[int, dict[str, Any]], None] | None = None,
              workdir: Path | None = None, *, backend: Backend | None = None, stop: Any = None,
              done: Mapping[str, Mapping[str, Any]] | None = None, source: ConfigSource | None = None) -> SweepResult:
    """Run every condition of ``sweep``: submit each to an executor and collect the rows.

    One loop for every executor. ``backend``: where to run (the caller opens and closes it, e.g.
    a Dask cluster, :func:`fleet.run.cluster.dask_backend`); None: :func:`local_backend` with
    ``jobs`` (a real-time sweep: one run at a time, ``jobs`` ignored, files in ``workdir``).
    Rows come back in any order and are returned in grid order; ``on_done(index, row)`` is
    called as each run ends (for a progress bar).

    ``stop``: anything true once the sweep should end early (a :class:`~fleet.net.samples.StopFlag`
    set by a signal). It is looked at every :data:`POLL_S`; then the runs not yet finished are
    cancelled, runs that still finish are kept, and the result is ``partial``. A run that fails
    after the stop is not a result. ``done``: rows of an earlier sweep with the same
    :meth:`Sweep.identity`, by condition name (:func:`load_resume`): those are not run again.
    ``source``: the configuration text (default: read ``sweep.config_path`` once); it goes with
    every task.

    A task that raises is a row with its ``fault`` (the sweep goes on), except a UsageError
    (the configuration itself is unusable: raised, the sweep ends) and a broken executor (a
    pool whose worker died): the sweep then ends ``partial`` with ``fault`` set.
    """
    source = source or ConfigSource.read(sweep.config_path)
    sweep.check(source)
    if sweep.realtime and workdir is None:
        raise ValueError("a real-time sweep needs a workdir for its configurations and logs")
    if sweep.realtime and backend is not None:
        raise ValueError("a real-time sweep runs on this host, one run at a time")
    conds = sweep.conditions()
    done = done or {}
    rows: list[dict[str, Any] | None] = [dict(done[c.name]) if c.name in done else None for c in conds]
    summaries: list[dict[str, Any] | None] = [None] * len(conds)
    reused = sum(r is not None for r in rows)
    todo = [i for i, r in enumerate(rows) if r is None]
    wd = None if workdir is None else str(Path(workdir).resolve())
    tasks = {i: Task(source, conds[i], sweep.duration_s, sweep.realtime, wd) for i in todo}
    state = {"fault": ""}
    start = time.perf_counter()

    def collect(fut: cf.Future, i: int) -> None:
        if fut.cancelled():  # cancelled by someone else: the executor lost it
            if not stop:
                state["fault"] = state["fault"] or f"the executor cancelled run {conds[i].name} (its cluster gone?)"
            return
        exc = fut.exception()
        if exc is None:
            rows[i], summaries[i] = fut.result()
        elif stop:  # interrupted with the sweep: not a result (it runs again on resume)
            return
        elif isinstance(exc, UsageError):
            raise exc
        elif isinstance(exc, cf.BrokenExecutor):
            state["fault"] = state["fault"] or f"{type(exc).__name__}: {exc}"
            return
        else:
            rows[i] = _fault_row(tasks[i], exc)
        if on_done:
            on_done(i, rows[i])  # type: ignore[arg-type]

    name, slots = "nothing left to run", 0
    pending: set[cf.Future] = set()
    futures: dict[cf.Future, int] = {}
    with contextlib.ExitStack() as stack:
        if todo and not stop:
            if backend is None:
                backend = stack.enter_context(local_backend(1 if sweep.realtime else min(jobs, len(todo))))
            name, slots = backend.name, backend.slots
            futures = {backend.executor.submit(run_task, tasks[i]): i for i in todo}
            pending = set(futures)
            try:
                while pending and not stop and not state["fault"]:
                    ready, pending = cf.wait(pending, timeout=POLL_S, return_when=cf.FIRST_COMPLETED)
                    for fut in sorted(ready, key=futures.__getitem__):
                        collect(fut, futures[fut])
            finally:
                for fut in pending:
                    fut.cancel()
    for fut in sorted(pending, key=futures.__getitem__):  # stopped early: keep what finished anyway
        if fut.done() and not fut.cancelled():
            collect(fut, futures[fut])
    finished = [i for i, r in enumerate(rows) if r is not None]
    return SweepResult(
        sweep, [rows[i] for i in finished], [summaries[i] for i in finished],  # type: ignore[misc]
        time.perf_counter() - start, slots, [conds[i] for i in finished], total=len(conds),
        partial=len(finished) < len(conds), reused=reused, executor=name,
        stopped_by=str(getattr(stop, "reason", "") or "stop") if stop else "", fault=state["fault"],
        identity=sweep.identity(source))


def load_resume(out: Path, identity: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """The rows an earlier sweep wrote into ``out``, by condition name, for :func:`run_sweep`'s ``done``.

    Raises ConfigError (field ``--resume``) if ``out`` holds no sweep, or one whose
    :meth:`Sweep.identity` differs from ``identity``, naming what differs.
    """
    out = Path(out)
    meta_path, results_path = out / "sweep.json", out / "results.json"
    try:
        meta = json.loads(meta_path.read_text())
        rows = json.loads(results_path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError("--resume", f"{out} holds no fleet-stress sweep ({Path(exc.filename).name} not found)") from None
    except (OSError, ValueError) as exc:
        raise ConfigError("--resume", f"cannot read the sweep in {out}: {exc}") from None
    theirs = meta.get("identity") if isinstance(meta, dict) else None
    if not isinstance(theirs, dict) or "config_hash" not in meta:
        raise ConfigError("--resume", f"{meta_path} has no configuration hash (written before --resume existed)")
    if meta["config_hash"] != config_hash(identity):
        ours = json_ready(dict(identity))
        raise ConfigError("--resume", f"{out} was swept with {_differences(theirs, ours)}; resume with the same "
                                      f"options, or sweep into another --out")
    names = meta.get("runs_done")
    if not isinstance(names, list) or not isinstance(rows, list) or len(names) != len(rows):
        raise ConfigError("--resume", f"{results_path} and {meta_path} do not list the same runs")
    return dict(zip(names, rows))


_IDENTITY_FLAGS = {"config_sha256": "--config", "mode": "--realtime", "laws": "--law", "duration_s": "--duration",
                   "phase": "--phase", "profile": "--profile", "burst": "--burst", "jitters_ms": "--jitter-ms"}


def _differences(theirs: Mapping[str, Any], ours: Mapping[str, Any]) -> str:
    def show(value: Any) -> str:
        if isinstance(value, list):
            return ",".join("default" if v is None else f"{v:g}" if isinstance(v, float) else str(v) for v in value)
        return "default" if value is None else f"{value:g}" if isinstance(value, float) else str(value)

    parts = []
    for key in dict.fromkeys([*ours, *theirs]):
        a, b = theirs.get(key), ours.get(key)
        if a == b:
            continue
        if key == "config_sha256":
            parts.append(f"another configuration text (--config: sha256 {str(a)[:12]} there, {str(b)[:12]} now)")
        else:
            parts.append(f"{_IDENTITY_FLAGS.get(key, key)} {show(a)} (now {show(b)})")
    return "; ".join(parts) or "other options"


# ------------------------------------------------------------------ reductions


def _failed(row: Mapping[str, Any], keys: Sequence[str] = VIOLATION_KEYS) -> bool:
    """A run that violated one of ``keys``, or never started (a fault counts against the law)."""
    if row.get("fault"):
        return True
    return any(row[f"violation_{k}"] for k in keys)


def _median(values: Iterable[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.median(vals)) if vals else None


def aggregate(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One cell per condition (law, jitter, loss, latency), over seeds, in table order.

    ``violation_rate``: share of seeds with any violation (or a fault); ``ppc_violation_rate``
    the same for the distance bounds (eq. 22) alone; ``kinds``: the bounds violated in some
    seed; medians and the minimum of the worst margin over seeds.
    """
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["law"], row["jitter_ms"], row["loss"], row["latency_ms"]), []).append(row)
    cells = []
    for (law, jitter, loss, latency), group in groups.items():
        n = len(group)
        margins = [r["worst_margin"] for r in group if r["worst_margin"] is not None]
        cells.append({
            "law": law, "jitter_ms": jitter, "loss": loss, "latency_ms": latency, "runs": n,
            "violations": sum(_failed(r) for r in group),
            "violation_rate": sum(_failed(r) for r in group) / n,
            "ppc_violation_rate": sum(_failed(r, ("ppc",)) for r in group) / n,
            "kinds": [k for k in VIOLATION_KEYS if any(r[f"violation_{k}"] for r in group)],
            "faults": sum(bool(r.get("fault")) for r in group),
            "worst_margin_median": _median(margins),
            "worst_margin_min": min(margins) if margins else None,
            "final_error_max_median": _median(r["final_error_max"] for r in group),
            "settling_time_s_median": _median(r["settling_time_s"] for r in group),
            "delivery_ratio_median": _median(r["delivery_ratio"] for r in group),
            "delay_p99_ms_median": _median(r["delay_p99_ms"] for r in group),
            "saturated_fraction_median": _median(r["saturated_fraction"] for r in group),
        })
    return cells


def frontier(cells: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per law, jitter and loss: the largest latency the law holds every bound at.

    ``holds_up_to_ms``: the largest tested latency L such that no seed violates any bound at
    any tested latency <= L (None: it fails already at the smallest). ``first_violation_ms``:
    the smallest tested latency where some seed violates a bound (None: none in the grid);
    the true threshold lies between the two. ``clean_above_ms``: tested latencies above the
    first violation where no seed failed (a non-monotone response). ``ppc_*``: the same for
    the distance bounds (eq. 22) alone. ``majority_*``: the same with "most seeds hold"
    (violation rate below 1/2) instead of "every seed holds".
    """
    lines: dict[tuple, list[Mapping[str, Any]]] = {}
    for c in cells:
        lines.setdefault((c["law"], c["jitter_ms"], c["loss"]), []).append(c)
    out = []
    for (law, jitter, loss), group in lines.items():
        group = sorted(group, key=lambda c: c["latency_ms"])
        entry: dict[str, Any] = {"law": law, "jitter_ms": jitter, "loss": loss,
                                 "latencies_ms": [c["latency_ms"] for c in group]}
        for prefix, rate, limit in (("", "violation_rate", 0.0), ("ppc_", "ppc_violation_rate", 0.0),
                                    ("majority_", "violation_rate", 0.5)):
            def fails(c, rate=rate, limit=limit):
                return c[rate] > 0 if limit == 0 else c[rate] >= limit

            holds = first = None
            for c in group:
                if fails(c):
                    first = c["latency_ms"]
                    break
                holds = c["latency_ms"]
            entry[f"{prefix}holds_up_to_ms"] = holds
            entry[f"{prefix}first_violation_ms"] = first
            entry[f"{prefix}clean_above_ms"] = ([c["latency_ms"] for c in group
                                                 if first is not None and c["latency_ms"] > first and not fails(c)])
        out.append(entry)
    return out


# ------------------------------------------------------------------ files


def _csv_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> Path:
    """``results.csv``: :data:`COLUMNS`, booleans as true/false, missing values empty."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for row in rows:
        w.writerow([_csv_value(row.get(c)) for c in COLUMNS])
    Path(path).write_text(buf.getvalue())
    return Path(path)


def write_json(path: Path, rows: Sequence[Mapping[str, Any]]) -> Path:
    """``results.json``: a list of row objects with the keys of :data:`COLUMNS`."""
    Path(path).write_text(json.dumps([{c: row.get(c) for c in COLUMNS} for row in json_ready(list(rows))],
                                     indent=1) + "\n")
    return Path(path)


def _panels(cells: Sequence[Mapping[str, Any]]) -> list[tuple[str, float | None]]:
    return list(dict.fromkeys((c["law"], c["jitter_ms"]) for c in cells))


def _panel_title(law: str, jitter: float | None, several_jitters: bool) -> str:
    return f"{law}, jitter {jitter:g} ms" if several_jitters and jitter is not None else law


def _fmt_margin(x: float | None) -> str:
    """A margin in at most five characters: 0.43, -2.13, -350, -1.3e3."""
    if x is None:
        return "-"
    if abs(x) < 10:
        return f"{x:.2f}"
    if abs(x) < 1e3:
        return f"{x:.0f}"
    exp = math.floor(math.log10(abs(x)))
    return f"{x / 10**exp:.1f}e{exp}"


def write_figures(out: Path, cells: Sequence[Mapping[str, Any]], front: Sequence[Mapping[str, Any]],
                  title: str, heatmap_name: str = "heatmaps.png", frontier_name: str = "frontier.png",
                  dpi: int | None = None) -> list[Path]:
    """``heatmaps.png`` (rows: median worst margin, violation rate; one column per law) and
    ``frontier.png`` (holds-up-to latency vs loss, one line per law); ``dpi`` None: the run
    figures' (:data:`fleet.log.figures.DPI`)."""
    # matplotlib here, not at the top: every sweep worker imports this module (0.5 s each)
    from matplotlib.colors import TwoSlopeNorm

    from fleet.log.figures import DPI, plt

    dpi = DPI if dpi is None else dpi
    out = Path(out)
    panels = _panels(cells)
    several = len({j for _, j in panels}) > 1
    lat = sorted({c["latency_ms"] for c in cells})
    loss = sorted({c["loss"] for c in cells})
    ncols = len(panels)
    fig, axes = plt.subplots(2, ncols, figsize=(0.75 * len(lat) * ncols + 2.4, 1.9 + 0.95 * len(loss) * 2),
                             squeeze=False, constrained_layout=True)
    norm = TwoSlopeNorm(vmin=-1.0, vcenter=0.0, vmax=1.0)
    for col, (law, jit) in enumerate(panels):
        margin = np.full((len(loss), len(lat)), np.nan)
        rate = np.full((len(loss), len(lat)), np.nan)
        counts: dict[tuple[int, int], str] = {}
        labels: dict[tuple[int, int], str] = {}
        for c in cells:
            if (c["law"], c["jitter_ms"]) != (law, jit):
                continue
            i, j = loss.index(c["loss"]), lat.index(c["latency_ms"])
            m = c["worst_margin_median"]
            margin[i, j] = np.nan if m is None else m
            labels[i, j] = _fmt_margin(m)
            rate[i, j] = c["violation_rate"]
            counts[i, j] = f"{c['violations']}/{c['runs']}"
        ax_m, ax_v = axes[0, col], axes[1, col]
        im_m = ax_m.imshow(np.clip(margin, -1, 1), cmap="RdYlGn", norm=norm, origin="lower", aspect="auto")
        im_v = ax_v.imshow(rate, cmap="Reds", vmin=0.0, vmax=1.0, origin="lower", aspect="auto")
        for (i, j), text in labels.items():
            ax_m.text(j, i, text, ha="center", va="center", fontsize=7)
        for (i, j), text in counts.items():
            ax_v.text(j, i, text, ha="center", va="center", fontsize=7,
                      color="white" if rate[i, j] > 0.6 else "black")
        name = _panel_title(law, jit, several)
        ax_m.set_title(f"{name}\nworst margin (median over seeds)", fontsize=9)
        ax_v.set_title(f"{name}\nruns violating a bound", fontsize=9)
        for ax in (ax_m, ax_v):
            ax.set_xticks(range(len(lat)), [f"{x:g}" for x in lat], fontsize=8)
            ax.set_yticks(range(len(loss)), [f"{x:g}" for x in loss], fontsize=8)
            ax.set_xlabel("one-way latency [ms]", fontsize=8)
            ax.set_ylabel("loss", fontsize=8)
        if col == ncols - 1:
            fig.colorbar(im_m, ax=ax_m, shrink=0.9, label="margin (clipped to ±1)")
            fig.colorbar(im_v, ax=ax_v, shrink=0.9, label="violation rate")
    fig.suptitle(title, fontsize=10)
    written = [out / heatmap_name]
    fig.savefig(written[0], dpi=dpi)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.4, 4.0), constrained_layout=True)
    lines = list(dict.fromkeys((f["law"], f["jitter_ms"]) for f in front))
    top = max(lat)
    for k, (law, jit) in enumerate(lines):
        pts = sorted((f for f in front if (f["law"], f["jitter_ms"]) == (law, jit)), key=lambda f: f["loss"])
        x = np.array([f["loss"] for f in pts])
        holds = np.array([np.nan if f["holds_up_to_ms"] is None else f["holds_up_to_ms"] for f in pts])
        fails = np.array([np.nan if f["first_violation_ms"] is None else f["first_violation_ms"] for f in pts])
        color = f"C{k % 10}"
        label = _panel_title(law, jit, several)
        most = np.array([np.nan if f["majority_holds_up_to_ms"] is None else f["majority_holds_up_to_ms"] for f in pts])
        for y, style, alpha, what in ((holds, "o-", 1.0, "holds up to"), (fails, "x--", 0.7, "first violation"),
                                      (most, "s:", 0.6, "most seeds hold up to")):
            if np.isfinite(y).any() and not (what == "most seeds hold up to" and np.array_equal(y, holds, equal_nan=True)):
                ax.plot(x, y, style, color=color, alpha=alpha, markersize=4 if what.startswith("most") else 6,
                        label=f"{label}: {what}")
        ax.fill_between(x, np.nan_to_num(holds, nan=0.0), np.where(np.isnan(fails), top, fails),
                        color=color, alpha=0.12, linewidth=0)
        clean = np.isnan(fails)
        if clean.any():
            ax.plot(x[clean], np.full(clean.sum(), top), "^", color=color, markersize=9,
                    label=f"{label}: no violation up to {top:g} ms")
    ax.set_xlabel("loss (both directions)")
    ax.set_ylabel("one-way latency [ms]")
    ax.set_ylim(bottom=0, top=top * 1.08 if top > 0 else 1)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title(f"{title}: latency frontier (no violation in any seed)", fontsize=9)
    written.append(out / frontier_name)
    fig.savefig(written[1], dpi=dpi)
    plt.close(fig)
    return written


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x:g}"


def _num(x: float | None, fmt: str = ".3g") -> str:
    return "-" if x is None else format(x, fmt)


def _robot_model(config: FleetConfig) -> str:
    rm = config.robot_model
    name = config.raw.get("robot_model", "amigobot")
    name = name if isinstance(name, str) else "custom"
    return (f"{name} (v_max {rm.v_max:g} m/s, w_max {rm.w_max:.3g} rad/s, accel {rm.accel_v:g} m/s², "
            f"watchdog {rm.watchdog_s:g} s)")


def finding(front: Sequence[Mapping[str, Any]]) -> list[str]:
    """One sentence per law and jitter: where it stops holding its bounds."""
    out = []
    for law, jit in dict.fromkeys((f["law"], f["jitter_ms"]) for f in front):
        parts = []
        for f in sorted((f for f in front if (f["law"], f["jitter_ms"]) == (law, jit)), key=lambda f: f["loss"]):
            if f["first_violation_ms"] is None:
                parts.append(f"loss {f['loss']:g}: no violation up to {max(f['latencies_ms']):g} ms")
            elif f["holds_up_to_ms"] is None:
                parts.append(f"loss {f['loss']:g}: violated already at {f['first_violation_ms']:g} ms")
            else:
                parts.append(f"loss {f['loss']:g}: holds up to {f['holds_up_to_ms']:g} ms, "
                             f"first violation at {f['first_violation_ms']:g} ms")
            most = f["majority_holds_up_to_ms"]
            if f["first_violation_ms"] is not None and most != f["holds_up_to_ms"]:
                parts[-1] += (" (most seeds: violated already at the lowest)" if most is None else
                              f" (most seeds hold up to {most:g} ms)")
        jtxt = "" if jit is None else f" (jitter {jit:g} ms)"
        out.append(f"**{law}**{jtxt}: " + "; ".join(parts) + ".")
    return out


def _budget_line(rows: Sequence[Mapping[str, Any]], rate_hz: float) -> str:
    """The report's line on the controller's compute: the runs the real loop could not keep up with."""
    over = [r for r in rows if r.get("over_budget")]
    p99 = [r["control_compute_p99_ms"] for r in rows if r.get("control_compute_p99_ms") is not None]
    budget_ms = 500.0 / rate_hz
    worst = f"worst p99 {max(p99):.2f} ms" if p99 else "not measured"
    if not over:
        return (f"- controller compute per tick: every run within budget (p99 below half the period, "
                f"{budget_ms:g} ms; {worst})")
    names = ", ".join(f"{r['law']} {r['latency_ms']:g} ms/{r['loss']:g}/s{r['seed']}" for r in over[:10])
    return (f"- **{len(over)} of {len(rows)} runs over the compute budget** (controller compute p99 above half the "
            f"period, {budget_ms:g} ms; {worst}): the real loop would fall behind, so their verdicts do not carry "
            f"over to real time: {names}{' ...' if len(over) > 10 else ''}")


def write_report(path: Path, result: SweepResult, cells: Sequence[Mapping[str, Any]],
                 front: Sequence[Mapping[str, Any]], config: FleetConfig,
                 heatmap_href: str = "heatmaps.png", frontier_href: str = "frontier.png") -> Path:
    """``report.md``: the grid, the frontier (sentence, table, figure), heat maps, every cell."""
    sw = result.sweep
    mode = MODE_REALTIME if sw.realtime else MODE_VIRTUAL
    duration = config.duration_s if sw.duration_s is None else sw.duration_s
    rows = result.rows
    jit = sorted({r["jitter_ms"] for r in rows})
    link = (f"latency = mean one-way delay on both downlink and uplink; jitter {', '.join(f'{j:g}' for j in jit)} ms "
            f"(std, normal distribution truncated at 0{'' if sw.profile is None else ', or the profile’s'}); ")
    if sw.burst is not None:
        link += (f"loss = long-run Gilbert-Elliott loss rate on both directions, mean burst {sw.burst:g} packets "
                 f"(r = {1 / sw.burst:.3g})")
    else:
        link += "loss = independent loss probability on both directions"
    if sw.profile:
        link += f"; starting from profile {sw.profile}"
    if not sw.realtime:
        link += ("; report phases: seeded random offsets from the ticks (a state waits 0 to 1 period for its tick, "
                 "as in real time)" if sw.phase == "random" else
                 "; report phases aligned (every state lands on a tick: the best case)")
    lines = [
        f"# fleet-stress: {config.name} ({'real time over Zenoh' if sw.realtime else 'virtual time'})",
        "",
        f"- configuration: `{sw.config_path}`; robot model {_robot_model(config)}; "
        f"{config.rate_hz:g} Hz; {duration:g} s per run",
        f"- grid: laws {', '.join(sw.laws)}; latency {', '.join(f'{x:g}' for x in sw.latencies_ms)} ms; "
        f"loss {', '.join(f'{x:g}' for x in sw.losses)}; seeds 0..{sw.seeds - 1} "
        f"(network.seed); {result.total or len(rows)} runs, mode `{mode}`",
        f"- link: {link}",
        f"- wall time {result.wall_s:.1f} s on {result.executor}"
        + (f" ({result.ran} runs; {result.reused} reused from the earlier sweep in this folder, `--resume`)"
           if result.reused else ""),
        *([f"- **partial: {len(rows)} of {result.total} runs finished** (stopped by "
           f"{result.fault or result.stopped_by}); `fleet-stress --resume DIR` with the same options runs the rest"]
          if result.partial else []),
        "- a run *violates* when any prescribed bound is crossed at some sample: distance (ppc, eq. 22), "
        "collision or connectivity (eq. 14), or heading (theta_max beta_theta); a run that never "
        "started counts as failing",
        _budget_line(rows, config.rate_hz),
        "",
        "## Frontier",
        "",
        "The largest tested latency at which no seed violates any bound, at every tested latency up to it "
        "(\"holds up to\"), and the first tested latency where some seed does: the threshold lies between.",
        "",
        *finding(front),
        "",
        "| law | jitter [ms] | loss | holds up to [ms] | first violation [ms] | distance bounds hold up to [ms] "
        "| distance bounds first violated [ms] | most seeds hold up to [ms] | clean above the first violation [ms] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for f in front:
        lines.append(f"| {f['law']} | {_ms(f['jitter_ms'])} | {f['loss']:g} | {_ms(f['holds_up_to_ms'])} | "
                     f"{_ms(f['first_violation_ms'])} | {_ms(f['ppc_holds_up_to_ms'])} | "
                     f"{_ms(f['ppc_first_violation_ms'])} | {_ms(f['majority_holds_up_to_ms'])} | "
                     f"{', '.join(f'{x:g}' for x in f['clean_above_ms']) or '-'} |")
    lines += [
        "",
        f"![frontier]({frontier_href})",
        "",
        "## Heat maps",
        "",
        "Top: worst normalised margin to the prescribed bounds over the run (median over seeds; 1 at zero "
        "error, 0 on a bound, negative beyond; colours clipped to ±1). Bottom: runs violating a bound.",
        "",
        f"![heat maps]({heatmap_href})",
        "",
        "## Every condition",
        "",
        "| law | jitter [ms] | loss | latency [ms] | violating runs | bounds violated | worst margin median (min) "
        "| final max abs(e) median [m] | settling median [s] | delivery median | delay p99 median [ms] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        lines.append(
            f"| {c['law']} | {_ms(c['jitter_ms'])} | {c['loss']:g} | {c['latency_ms']:g} | "
            f"{c['violations']}/{c['runs']} | {', '.join(c['kinds']) or '-'}"
            f"{' (+' + str(c['faults']) + ' faults)' if c['faults'] else ''} | "
            f"{_fmt_margin(c['worst_margin_median'])} ({_fmt_margin(c['worst_margin_min'])}) | "
            f"{_num(c['final_error_max_median'])} | {_num(c['settling_time_s_median'])} | "
            f"{_num(c['delivery_ratio_median'], '.3f')} | {_num(c['delay_p99_ms_median'], '.1f')} |")
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


def write_outputs(out: Path, result: SweepResult, config: FleetConfig, figures: bool = True,
                  summaries: bool = True) -> dict[str, Path]:
    """Every file of a sweep in ``out``: results.csv/json, sweep.json (the grid and wall time),
    runs/NAME.summary.json per run, heatmaps.png, frontier.png, report.md."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cells = aggregate(result.rows)
    front = frontier(cells)
    paths = {"csv": write_csv(out / "results.csv", result.rows), "json": write_json(out / "results.json", result.rows)}
    sweep = {k: v for k, v in asdict(result.sweep).items()}
    meta = {"sweep": sweep, "runs": len(result.rows), "runs_total": result.total, "partial": result.partial,
            "stopped_by": result.stopped_by or None, "fault": result.fault or None, "reused": result.reused,
            "jobs": result.jobs, "executor": result.executor, "wall_s": result.wall_s,
            "identity": result.identity, "config_hash": config_hash(result.identity),
            "runs_done": [c.name for c in result.conditions], "cells": cells, "frontier": front}
    (out / "sweep.json").write_text(json.dumps(json_ready(meta), indent=1) + "\n")
    paths["sweep"] = out / "sweep.json"
    if summaries:
        runs = out / "runs"
        runs.mkdir(exist_ok=True)
        for cond, summary in zip(result.conditions, result.summaries, strict=True):
            if summary is not None:
                (runs / f"{cond.name}.summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    if figures and result.rows:
        title = f"{config.name}, {'real time' if result.sweep.realtime else 'virtual time'}"
        heat, front_png = write_figures(out, cells, front, title)
        paths["heatmaps"], paths["frontier"] = heat, front_png
    paths["report"] = write_report(out / "report.md", result, cells, front, config)
    return paths
