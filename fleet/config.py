"""Configuration loading and validation (../shared/CONTRACTS.md, section 2).

``load_config(path)`` returns a frozen :class:`FleetConfig` or raises
:class:`~fleet.errors.ConfigError` naming the offending field path, the value
and what was expected. Nothing is started before a configuration is valid.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from emulator.arcos import ArcosParams, parse_link_spec
from emulator.firmware import FirmwareParams
from emulator.link import NetworkParams
from fleet.control.barriers import PerformanceFunction
from fleet.control.compensation import parse_compensation
from fleet.control.formation import (
    LAWS,
    BaselineParams,
    ControllerConfig,
    ControlSetup,
    FormationSpec,
    PPCParams,
    Reference,
    build_law,
)
from fleet.control.generate import GENERATORS, MAX_ROBOTS, GenerateParams, offsets_for
from fleet.control.generate import build as build_generated
from fleet.control.rigidity import RigidityProblem, check_formation, parse_rigidity_monitor
from fleet.control.safety import parse_safety
from fleet.errors import ConfigError, check_keys
from fleet.expr import ExpressionError, parse_expression

__all__ = [
    "FleetConfig",
    "RobotSpec",
    "RuntimeConfig",
    "LAWS",
    "load_config",
    "load_config_text",
    "read_config_text",
    "parse_config",
]

#: Longest run accepted [s] (11.6 days): beyond it tick counts overflow and runs never end.
MAX_DURATION_S = 1e6
#: Largest robot id: ids travel as signed 64-bit integers (fleet.net.wire.MAX_SEQ).
MAX_ROBOT_ID = 2**63 - 1
#: Points of [0, duration_s] at which the reference velocity must be finite.
_V0_SAMPLES = 101
AGENT_LOSS_POLICIES = ("stop", "continue")
#: ``runtime.on_breach`` (:class:`fleet.run.protocol.BreachPolicy`); unset, each command has its
#: default: ``stop`` for fleet-controller, ``continue`` for fleet-sim and fleet-stress.
BREACH_POLICIES = ("stop", "hold", "continue")
#: ``runtime.nice`` when unset: the control loop and the agents it spawns ahead of other work on
#: the machine (two busy processes beside a 100-robot compensated run made it miss ticks); a
#: process without the privilege to lower its niceness runs at the one it has.
DEFAULT_NICE = -5
_ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


# ---------------------------------------------------------------- value checks


def _mapping(value: Any, path: str) -> Mapping:
    if not isinstance(value, Mapping):
        raise ConfigError(path, f"expected a mapping, got {type(value).__name__}", value)
    return value


def _number(value: Any, path: str, *, positive: bool = False, nonnegative: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(path, "expected a number", value)
    x = float(value)
    if not math.isfinite(x):
        raise ConfigError(path, "expected a finite number", value)
    if positive and x <= 0.0:
        raise ConfigError(path, "expected a positive number", value)
    if nonnegative and x < 0.0:
        raise ConfigError(path, "expected a non-negative number", value)
    return x


def _per_item(value: Any, count: int, what: str, path: str, **checks: bool) -> np.ndarray:
    """One number for all, or a list of exactly `count` numbers (one per `what`)."""
    if isinstance(value, (list, tuple)):
        if len(value) != count:
            raise ConfigError(path, f"expected one number or {count} (one per {what}), got {len(value)}")
        return np.array([_number(v, f"{path}[{i}]", **checks) for i, v in enumerate(value)])
    return np.full(count, _number(value, path, **checks))


def _string(value: Any, path: str) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(path, "expected a non-empty string", value)
    return value


# ------------------------------------------------------------------ records


@dataclass(frozen=True)
class RobotSpec:
    """One robot: positive integer id and initial pose (x m, y m, theta rad), world frame.

    ``arcos``: where its ARCOS server is (``tcp:HOST:PORT`` or ``serial:DEVICE[@BAUD]``, as
    written), None for an emulated robot; ``emulate_network``: an ARCOS robot's agent applies the
    ``network`` block too (off by default: its link is real).
    """

    id: int
    pose: tuple[float, float, float]
    arcos: str | None = None
    emulate_network: bool = False


@dataclass(frozen=True)
class RuntimeConfig:
    """How the real-time run meets its agents.

    listen : Zenoh endpoints the controller listens on (empty: a free loopback port).
    startup_timeout_s : how long to wait for every agent's liveliness token.
    on_agent_loss : "stop" (stop all, exit 3) or "continue" (keep controlling the others).
    max_state_age_s : a robot whose newest state is older than this at a tick is stale [s].
    on_breach : "stop", "hold" or "continue" (:data:`BREACH_POLICIES`); None: the command's
        default (:meth:`breach_policy`).
    stop_timeout_s : longest wait at the end of a run for every robot to report it stopped [s].
    claim_window_s : how long the controller claims the fleet before it spawns agents or drives
        [s] (:mod:`fleet.run.claim`: long enough for a claim token to reach every session).
    nice : the scheduling niceness ``fleet-controller`` runs at, and the agents it spawns inherit
        (-20..19; default :data:`DEFAULT_NICE`); None leaves the inherited one.
    nice_given : the configuration set ``nice`` (a refused default goes unsaid: one line more
        would make every fault of an unprivileged run two lines).
    """

    listen: tuple[str, ...] = ()
    startup_timeout_s: float = 20.0
    on_agent_loss: str = "stop"
    max_state_age_s: float = 1.0
    on_breach: str | None = None
    stop_timeout_s: float = 3.0
    claim_window_s: float = 0.5
    nice: int | None = DEFAULT_NICE
    nice_given: bool = False

    def breach_policy(self, default: str) -> str:
        """``on_breach``, or ``default`` (the command's) when the configuration leaves it unset."""
        return self.on_breach or default


@dataclass(frozen=True)
class FleetConfig:
    """A validated configuration. ``raw`` is the YAML mapping as loaded, ``source_text`` the file text."""

    name: str
    fleet_id: str
    duration_s: float
    rate_hz: float
    robots: tuple[RobotSpec, ...]
    robot_model: FirmwareParams
    formation: FormationSpec
    reference_velocity: Reference
    controller: ControllerConfig
    network: NetworkParams
    logging_mcap: str
    zenoh: Mapping[str, Any]
    runtime: RuntimeConfig
    raw: Mapping[str, Any] = field(repr=False)
    source_text: str = field(repr=False, default="")
    source_path: str = ""
    #: the ``robot_model.arcos`` block: how an ARCOS robot encodes its state (AmigoBot defaults)
    arcos: ArcosParams = field(default_factory=ArcosParams)

    @property
    def robot_ids(self) -> tuple[int, ...]:
        return tuple(r.id for r in self.robots)

    @property
    def n(self) -> int:
        return len(self.robots)

    def robot(self, robot_id: int) -> RobotSpec:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise KeyError(robot_id)

    def initial_poses(self) -> np.ndarray:
        """(n, 3) array of initial poses [x m, y m, theta rad]."""
        return np.array([r.pose for r in self.robots], dtype=float)

    def v0(self, t: float) -> np.ndarray:
        """Reference velocity v0(t) [m/s], shape (2,)."""
        return self.reference_velocity.v0(t)

    def v0_dot(self, t: float) -> np.ndarray:
        """dv0/dt [m/s^2], shape (2,)."""
        return self.reference_velocity.v0_dot(t)

    @property
    def control(self) -> ControlSetup:
        """The sections a controller needs (robots, formation, controller, reference, robot model)."""
        return ControlSetup(self.robot_ids, self.initial_poses(), self.formation, self.controller,
                            self.reference_velocity, self.robot_model)

    def with_law(self, law: str) -> FleetConfig:
        """The same configuration driven by another law (validated like the file's)."""
        if law not in LAWS:
            raise ConfigError("controller.law", f"expected one of {', '.join(LAWS)}", law)
        raw = dict(self.raw)
        raw["controller"] = {**dict(raw.get("controller") or {}), "law": law}
        return parse_config(raw, self.source_text, self.source_path)

    def with_runtime(self, **keys: Any) -> FleetConfig:
        """The same configuration with ``runtime`` keys replaced (a command-line override), re-validated."""
        raw = dict(self.raw)
        raw["runtime"] = {**dict(raw.get("runtime") or {}), **keys}
        return parse_config(raw, self.source_text, self.source_path)

    def with_overrides(self, **top_level: Any) -> FleetConfig:
        """The same configuration with top-level keys replaced, re-validated."""
        raw = {**dict(self.raw), **top_level}
        return parse_config(raw, self.source_text, self.source_path)


# ------------------------------------------------------------------ sections

_TOP_KEYS = (
    "name",
    "fleet_id",
    "duration_s",
    "rate_hz",
    "robots",
    "robot_model",
    "formation",
    "reference_velocity",
    "controller",
    "network",
    "logging",
    "zenoh",
    "runtime",
)


def _robots(value: Any) -> tuple[RobotSpec, ...]:
    if not isinstance(value, list) or not value:
        raise ConfigError("robots", "expected a non-empty list of {id, pose}", value)
    robots: list[RobotSpec] = []
    seen: dict[int, int] = {}
    links: dict[tuple[str, str, int], int] = {}
    for k, item in enumerate(value):
        path = f"robots[{k}]"
        item = _mapping(item, path)
        check_keys(item, ("id", "pose", "arcos", "emulate_network"), path, required=("id", "pose"))
        rid = item["id"]
        if isinstance(rid, bool) or not isinstance(rid, int) or rid <= 0:
            raise ConfigError(f"{path}.id", "expected a positive integer", rid)
        if rid > MAX_ROBOT_ID:
            raise ConfigError(f"{path}.id", "expected at most 2**63 - 1 (a signed 64-bit integer on the wire)", rid)
        if rid in seen:
            raise ConfigError(f"{path}.id", f"duplicate robot id (also robots[{seen[rid]}])", rid)
        seen[rid] = k
        pose = item["pose"]
        if not isinstance(pose, (list, tuple)) or len(pose) != 3:
            raise ConfigError(f"{path}.pose", "expected [x, y, theta]", pose)
        arcos, emulate = _robot_link(item, k, links)
        robots.append(RobotSpec(rid, tuple(_number(p, f"{path}.pose[{i}]") for i, p in enumerate(pose)),
                                arcos, emulate))
    return tuple(robots)


def _robot_link(item: Mapping, k: int, links: dict[tuple[str, str, int], int]) -> tuple[str | None, bool]:
    """``robots[k]``'s ``arcos`` link spec (validated; one robot per link) and ``emulate_network``."""
    path = f"robots[{k}]"
    arcos = item.get("arcos")
    if arcos is not None:
        spec = parse_link_spec(arcos, f"{path}.arcos")
        key = (spec.kind, spec.where, spec.number if spec.kind == "tcp" else 0)
        if key in links:
            raise ConfigError(f"{path}.arcos", f"the same robot link as robots[{links[key]}]", arcos)
        links[key] = k
    emulate = item.get("emulate_network", False)
    if not isinstance(emulate, bool):
        raise ConfigError(f"{path}.emulate_network", "expected true or false", emulate)
    if emulate and arcos is None:
        raise ConfigError(f"{path}.emulate_network", "only for a robot with an arcos: link (an emulated "
                                                    "robot always has the network block)", emulate)
    return arcos, emulate


def _formation(value: Any, robots: tuple[RobotSpec, ...]) -> FormationSpec:
    value = _mapping(value, "formation")
    check_keys(value, ("edges", "distances"), "formation", required=("edges", "distances"))
    edges_raw, dist_raw = value["edges"], value["distances"]
    if not isinstance(edges_raw, list) or not edges_raw:
        raise ConfigError("formation.edges", "expected a non-empty list of [id_i, id_j]", edges_raw)
    index = {r.id: k for k, r in enumerate(robots)}
    edges_ids: list[tuple[int, int]] = []
    seen: set[frozenset[int]] = set()
    for k, e in enumerate(edges_raw):
        path = f"formation.edges[{k}]"
        if not isinstance(e, (list, tuple)) or len(e) != 2:
            raise ConfigError(path, "expected [id_i, id_j]", e)
        for rid in e:
            if isinstance(rid, bool) or not isinstance(rid, int) or rid not in index:
                raise ConfigError(path, f"names unknown robot {rid!r}; robots are {sorted(index)}", e)
        if e[0] == e[1]:
            raise ConfigError(path, "an edge joins two different robots", e)
        key = frozenset(e)
        if key in seen:
            raise ConfigError(path, "duplicate edge", e)
        seen.add(key)
        edges_ids.append((int(e[0]), int(e[1])))
    if not isinstance(dist_raw, list) or len(dist_raw) != len(edges_ids):
        got = len(dist_raw) if isinstance(dist_raw, list) else dist_raw
        raise ConfigError("formation.distances", f"expected a list of {len(edges_ids)} distances (one per edge)", got)
    distances = np.array([_number(d, f"formation.distances[{k}]", positive=True) for k, d in enumerate(dist_raw)])
    edges = np.array([[index[i], index[j]] for i, j in edges_ids], dtype=np.intp)
    positions = np.array([r.pose[:2] for r in robots])
    rng = np.random.default_rng(0)  # a deterministic search for the desired shape
    try:
        check = check_formation(len(robots), edges, distances, positions, rng)
    except RigidityProblem as problem:
        path = "formation.edges" if problem.edge is None else f"formation.edges[{problem.edge}]"
        ids = [robots[v].id for v in problem.vertices]
        detail = f" (robots {ids})" if ids else ""
        raise ConfigError(path, f"{problem}{detail}") from None
    return FormationSpec(tuple(edges_ids), edges, distances, check.desired_positions)


#: Generated formations above this size skip check_formation's generic search (dense
#: least squares and an SVD, cubic in n): a Henneberg type-1 construction in non-degenerate
#: position is minimally and infinitesimally rigid by construction (fleet.control.generate).
GENERATED_CHECK_MAX = 500
_GENERATE_KEYS = ("generate", "n", "spacing", "seed", "perturbation", "heading_offset", "spread")


def _generate_params(value: Mapping) -> GenerateParams:
    """The ``formation: {generate: ...}`` block (documented in fleet.control.generate and the README)."""
    check_keys(value, _GENERATE_KEYS, "formation", required=("generate", "n", "spacing"))
    kind = value["generate"]
    if kind not in GENERATORS:
        raise ConfigError("formation.generate", f"expected one of {', '.join(GENERATORS)}", kind)
    n = value["n"]
    if isinstance(n, bool) or not isinstance(n, int) or not 2 <= n <= MAX_ROBOTS:
        raise ConfigError("formation.n", f"expected an integer number of robots in [2, {MAX_ROBOTS}]", n)
    spacing = _number(value["spacing"], "formation.spacing", positive=True)
    seed = value.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError("formation.seed", "expected a non-negative integer", seed)
    perturbation = _number(value.get("perturbation", 0.01 * spacing), "formation.perturbation", nonnegative=True)
    if perturbation >= 0.25 * spacing:
        raise ConfigError("formation.perturbation", f"must be below spacing / 4 = {0.25 * spacing:g} m", perturbation)
    offset = _number(value.get("heading_offset", 0.1), "formation.heading_offset", nonnegative=True)
    if offset >= math.pi / 2:
        raise ConfigError("formation.heading_offset", "must be below pi/2 (and below theta_max)", offset)
    if "spread" in value and kind != "henneberg":
        raise ConfigError("formation.spread", "only for generate: henneberg", value["spread"])
    spread = _number(value.get("spread", 0.2), "formation.spread", nonnegative=True)
    if spread > 0.3:
        raise ConfigError("formation.spread", "expected at most 0.3", spread)
    return GenerateParams(kind, n, spacing, seed, perturbation, offset, spread)


def _generated_ids(value: Any, n: int) -> list[int]:
    """Robot ids of a generated formation: 1..n, or the ``robots`` list (ids only)."""
    if value is None:
        return list(range(1, n + 1))
    if not isinstance(value, list) or len(value) != n:
        got = len(value) if isinstance(value, list) else value
        raise ConfigError("robots", f"with formation.generate, omit robots or list exactly formation.n = {n} ids", got)
    ids: list[int] = []
    seen: dict[int, int] = {}
    for k, item in enumerate(value):
        path = f"robots[{k}]"
        if isinstance(item, Mapping):
            if "pose" in item:
                raise ConfigError(f"{path}.pose", "a generated formation places every robot; give ids only")
            check_keys(item, ("id",), path, required=("id",))
            rid, where = item["id"], f"{path}.id"
        else:
            rid, where = item, path
        if isinstance(rid, bool) or not isinstance(rid, int) or rid <= 0:
            raise ConfigError(where, "expected a positive integer", rid)
        if rid in seen:
            raise ConfigError(where, f"duplicate robot id (also robots[{seen[rid]}])", rid)
        seen[rid] = k
        ids.append(rid)
    return ids


def _robots_and_formation(raw: Mapping) -> tuple[tuple[RobotSpec, ...], FormationSpec]:
    """The robots and the formation, listed (``robots`` + ``formation.edges``) or generated.

    Generated robots start with heading 0 here; :func:`_generated_headings` sets them once the
    law is known.
    """
    value = _mapping(raw["formation"], "formation")
    if "generate" not in value:
        if "robots" not in raw:
            raise ConfigError("robots", "is required (unless formation.generate builds the formation)")
        robots = _robots(raw["robots"])
        return robots, _formation(value, robots)
    params = _generate_params(value)
    ids = _generated_ids(raw.get("robots"), params.n)
    generated = build_generated(params)
    shape = generated.shape
    robots = tuple(RobotSpec(rid, (float(x), float(y), 0.0))
                   for rid, (x, y) in zip(ids, generated.initial_positions.tolist()))
    if params.n <= GENERATED_CHECK_MAX:
        try:
            check_formation(params.n, shape.edges, shape.distances, shape.positions, np.random.default_rng(0))
        except RigidityProblem as problem:  # a generator bug, not a user error; named anyway
            raise ConfigError("formation.generate", f"generated graph failed the rigidity check: {problem}") from None
    edges_ids = tuple((ids[i], ids[j]) for i, j in shape.edges.tolist())
    return robots, FormationSpec(edges_ids, shape.edges, shape.distances, shape.positions, params)


def _generated_headings(config: FleetConfig) -> FleetConfig:
    """Headings theta_i(0) = theta_id(0) + offset_i for a generated formation (Assumption 1 ii).

    theta_id(0) is the direction of u_i(0) (eq. 26) under the paper's law at the generated
    positions; it does not depend on the headings.
    """
    params = config.formation.generated
    tmax = config.controller.fixed_time_ppc.theta_max
    if params.heading_offset >= float(np.min(tmax)):
        raise ConfigError("formation.heading_offset", f"must be below theta_max ({float(np.min(tmax)):g} rad)",
                          params.heading_offset)
    poses = config.initial_poses()
    law = build_law(config.formation, config.controller, poses, "fixed_time_ppc")
    u = law.virtual_velocity(0.0, poses[:, :2], config.v0(0.0))
    theta = np.arctan2(u[:, 1], u[:, 0]) + offsets_for(params)
    theta = np.pi - np.mod(np.pi - theta, 2.0 * np.pi)  # (-pi, pi]
    robots = tuple(replace(r, pose=(r.pose[0], r.pose[1], float(th))) for r, th in zip(config.robots, theta))
    return replace(config, robots=robots)


def _robot_model(value: Any) -> tuple[FirmwareParams, ArcosParams]:
    """``robot_model``: the firmware model, and its ``arcos`` block (a mapping's key) parsed
    apart, through :meth:`ArcosParams.from_config`."""
    arcos_raw = None
    if isinstance(value, Mapping) and "arcos" in value:
        value = dict(value)
        arcos_raw = value.pop("arcos")
    return (FirmwareParams.from_config(value, "robot_model"),
            ArcosParams.from_config(arcos_raw, "robot_model.arcos"))


def _performance(value: Any, path: str, default: Mapping[str, float]) -> PerformanceFunction:
    value = _mapping(value if value is not None else default, path)
    check_keys(value, ("initial", "final", "rate"), path)
    merged = {**default, **value}
    initial = _number(merged["initial"], f"{path}.initial", positive=True)
    final = _number(merged["final"], f"{path}.final", positive=True)
    rate = _number(merged["rate"], f"{path}.rate", positive=True)
    if final >= initial:
        raise ConfigError(f"{path}.final", f"must be below initial ({initial})", final)
    return PerformanceFunction(initial, final, rate)


_PPC_DEFAULTS: dict[str, Any] = {
    "k": 1.0,
    "k1w": 1.0,
    "k2w": 0.1,
    "sensing_range": 5.0,
    "safe_distance": 0.6,
    "mu": 0.12,
    "theta_max": math.pi / 2,
    "beta": {"initial": 1.0, "final": 0.1, "rate": 0.025},
    "beta_theta": {"initial": 1.0, "final": 0.1, "rate": 0.03},
}
_BASELINE_DEFAULTS: dict[str, Any] = {"k": 2.0, "kw": 3.0}


def _controller(value: Any, n: int, formation: FormationSpec) -> ControllerConfig:
    value = _mapping(value if value is not None else {}, "controller")
    check_keys(value, ("law", "fixed_time_ppc", "distance_baseline", "latency_compensation", "safety",
                       "rigidity_monitor"), "controller")
    law = value.get("law", "fixed_time_ppc")
    if law not in LAWS:
        raise ConfigError("controller.law", f"expected one of {', '.join(LAWS)}", law)
    n_edges = len(formation.edges_ids)
    p = "controller.fixed_time_ppc"
    ppc_raw = _mapping(value.get("fixed_time_ppc") or {}, p)
    check_keys(ppc_raw, tuple(_PPC_DEFAULTS), p)
    ppc = {**_PPC_DEFAULTS, **ppc_raw}
    theta_max = _per_item(ppc["theta_max"], n, "robot", f"{p}.theta_max", positive=True)
    if np.any(theta_max > math.pi / 2 + 1e-12):
        raise ConfigError(f"{p}.theta_max", "must be at most pi/2 (eq. 31 is singular at pi/2)", ppc["theta_max"])
    params = PPCParams(
        k=_per_item(ppc["k"], n_edges, "edge", f"{p}.k", positive=True),
        k1w=_per_item(ppc["k1w"], n, "robot", f"{p}.k1w", positive=True),
        k2w=_per_item(ppc["k2w"], n, "robot", f"{p}.k2w", positive=True),
        sensing_range=_per_item(ppc["sensing_range"], n_edges, "edge", f"{p}.sensing_range", positive=True),
        safe_distance=_per_item(ppc["safe_distance"], n_edges, "edge", f"{p}.safe_distance", positive=True),
        mu=_number(ppc["mu"], f"{p}.mu", positive=True),
        theta_max=theta_max,
        beta=_performance(ppc_raw.get("beta"), f"{p}.beta", _PPC_DEFAULTS["beta"]),
        beta_theta=_performance(ppc_raw.get("beta_theta"), f"{p}.beta_theta", _PPC_DEFAULTS["beta_theta"]),
    )
    for k in range(n_edges):
        d = formation.distances[k]
        if params.safe_distance[k] >= d:
            raise ConfigError(
                f"{p}.safe_distance",
                f"must be below the desired distance {d:g} m of edge {list(formation.edges_ids[k])}",
                float(params.safe_distance[k]),
            )
        if d >= params.sensing_range[k]:
            raise ConfigError(
                formation.distance_path(k),
                f"desired distance must be below the sensing range {params.sensing_range[k]:g} m",
                float(d),
            )
    b = "controller.distance_baseline"
    base_raw = _mapping(value.get("distance_baseline") or {}, b)
    check_keys(base_raw, tuple(_BASELINE_DEFAULTS), b)
    base = {**_BASELINE_DEFAULTS, **base_raw}
    baseline = BaselineParams(
        k=_per_item(base["k"], n_edges, "edge", f"{b}.k", positive=True),
        kw=_per_item(base["kw"], n, "robot", f"{b}.kw", positive=True),
    )
    return ControllerConfig(law, params, baseline,
                            parse_compensation(value.get("latency_compensation"), "controller.latency_compensation"),
                            parse_safety(value.get("safety"), "controller.safety"),
                            parse_rigidity_monitor(value.get("rigidity_monitor"), "controller.rigidity_monitor"))


def _reference_velocity(value: Any) -> Reference:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ConfigError("reference_velocity", "expected [vx, vy]: two numbers or expressions in t", value)
    out = []
    for k, item in enumerate(value):
        try:
            out.append(parse_expression(item))
        except ExpressionError as exc:
            raise ConfigError(f"reference_velocity[{k}]", str(exc)) from None
    return Reference(out[0], out[1])


def _check_reference_finite(reference: Reference, duration: float) -> None:
    """v0(t) and dv0/dt finite over the whole run, not only at t = 0 (e.g. exp(1000*t))."""
    for k, expression in enumerate((reference.vx, reference.vy)):
        for t in np.linspace(0.0, duration, _V0_SAMPLES):
            t = float(t)
            try:
                ok = math.isfinite(expression(t)) and math.isfinite(expression.rate(t))
            except (ValueError, ZeroDivisionError, OverflowError):
                ok = False
            if not ok:
                raise ConfigError(f"reference_velocity[{k}]",
                                  f"{expression.text!r} or its derivative is not finite at t = {t:g} s "
                                  f"(within duration_s = {duration:g} s)")


def _runtime(value: Any) -> RuntimeConfig:
    value = _mapping(value if value is not None else {}, "runtime")
    check_keys(value, ("listen", "startup_timeout_s", "on_agent_loss", "max_state_age_s", "on_breach",
                       "stop_timeout_s", "claim_window_s", "nice"), "runtime")
    listen = value.get("listen", [])
    if isinstance(listen, str):
        listen = [listen]
    if not isinstance(listen, list) or not all(isinstance(x, str) and "/" in x for x in listen):
        raise ConfigError("runtime.listen", "expected Zenoh endpoints such as tcp/127.0.0.1:7447", listen)
    policy = value.get("on_agent_loss", "stop")
    if policy not in AGENT_LOSS_POLICIES:
        raise ConfigError("runtime.on_agent_loss", f"expected one of {', '.join(AGENT_LOSS_POLICIES)}", policy)
    timeout = _number(value.get("startup_timeout_s", 20.0), "runtime.startup_timeout_s", positive=True)
    max_age = _number(value.get("max_state_age_s", 1.0), "runtime.max_state_age_s", positive=True)
    on_breach = value.get("on_breach")
    if on_breach is not None and on_breach not in BREACH_POLICIES:
        raise ConfigError("runtime.on_breach", f"expected one of {', '.join(BREACH_POLICIES)}", on_breach)
    stop_timeout = _number(value.get("stop_timeout_s", 3.0), "runtime.stop_timeout_s", positive=True)
    claim_window = _number(value.get("claim_window_s", 0.5), "runtime.claim_window_s", positive=True)
    nice = value.get("nice", DEFAULT_NICE)
    if nice is not None and (isinstance(nice, bool) or not isinstance(nice, int) or not -20 <= nice <= 19):
        raise ConfigError("runtime.nice", "expected an integer niceness from -20 to 19, or null", nice)
    return RuntimeConfig(tuple(listen), timeout, policy, max_age, on_breach, stop_timeout, claim_window, nice,
                         "nice" in value)


def _check_assumption_1(robots, formation: FormationSpec, ppc: PPCParams) -> None:
    """Assumption 1 (i): every initial distance lies in (safe distance, sensing range)."""
    positions = np.array([r.pose[:2] for r in robots])
    rel = positions[formation.edges[:, 0]] - positions[formation.edges[:, 1]]
    d0 = np.hypot(rel[:, 0], rel[:, 1])
    for k, d in enumerate(d0):
        i, j = formation.edges_ids[k]
        if not ppc.safe_distance[k] < d < ppc.sensing_range[k]:
            raise ConfigError(
                "formation.perturbation" if formation.generated is not None else "robots",
                f"Assumption 1: initial distance of robots {i} and {j} is {d:.4g} m, outside "
                f"(safe distance {ppc.safe_distance[k]:g}, sensing range {ppc.sensing_range[k]:g})",
            )


def check_initial_angles(config: FleetConfig) -> None:
    """Assumption 1 (ii): |theta_i(0) - theta_id(0)| < theta_max under the paper's law."""
    poses = config.initial_poses()
    law = build_law(config.formation, config.controller, poses, "fixed_time_ppc")
    out = law(0.0, poses, config.v0(0.0), config.v0_dot(0.0))
    tmax = config.controller.fixed_time_ppc.theta_max
    for k, err in enumerate(out.theta_error):
        if not abs(err) < tmax[k]:
            raise ConfigError(
                f"robots[{k}].pose",
                f"Assumption 1: initial angle error {err:.4f} rad of robot {config.robots[k].id} "
                f"is not below theta_max {tmax[k]:.4f} rad",
            )


def parse_config(raw: Any, source_text: str = "", source_path: str = "") -> FleetConfig:
    """Validate a loaded YAML mapping into a :class:`FleetConfig`."""
    if raw is None:
        raise ConfigError("(file)", "the configuration is empty")
    raw = _mapping(raw, "(file)")
    check_keys(raw, _TOP_KEYS, "", required=("formation",))
    name = _string(raw.get("name", "fleet"), "name")
    if not _ID_PATTERN.match(name):
        raise ConfigError("name", "use letters, digits, '-' and '_' only (it names files)", name)
    fleet_id = _string(raw.get("fleet_id", name), "fleet_id")
    if not _ID_PATTERN.match(fleet_id):
        raise ConfigError("fleet_id", "use letters, digits, '-' and '_' only (it is a Zenoh key chunk)", fleet_id)
    duration = _number(raw.get("duration_s", 65.0), "duration_s", positive=True)
    if duration > MAX_DURATION_S:
        raise ConfigError("duration_s", f"expected at most {MAX_DURATION_S:g} s", duration)
    rate = _number(raw.get("rate_hz", 10.0), "rate_hz", positive=True)
    if rate > 1000:
        raise ConfigError("rate_hz", "expected at most 1000 Hz", rate)
    robots, formation = _robots_and_formation(raw)
    robot_model, arcos = _robot_model(raw.get("robot_model", "amigobot"))
    if 1.0 / rate >= robot_model.watchdog_s:
        raise ConfigError("rate_hz", f"the command period 1/rate_hz = {1.0 / rate:g} s must be shorter than "
                                     f"the robot's watchdog_s = {robot_model.watchdog_s:g} s (every robot "
                                     f"would stop between commands)", rate)
    reference = _reference_velocity(raw.get("reference_velocity", [0.0, 0.0]))
    _check_reference_finite(reference, duration)
    controller = _controller(raw.get("controller"), len(robots), formation)
    _check_assumption_1(robots, formation, controller.fixed_time_ppc)
    network = NetworkParams.from_config(raw.get("network"), "network")
    logging_raw = _mapping(raw.get("logging") or {}, "logging")
    check_keys(logging_raw, ("mcap",), "logging")
    mcap = _string(logging_raw.get("mcap", "logs/{name}-{stamp}.mcap"), "logging.mcap")
    zenoh = _mapping(raw.get("zenoh") or {}, "zenoh")
    config = FleetConfig(
        name=name,
        fleet_id=fleet_id,
        duration_s=duration,
        rate_hz=rate,
        robots=robots,
        robot_model=robot_model,
        formation=formation,
        reference_velocity=reference,
        controller=controller,
        network=network,
        logging_mcap=mcap,
        zenoh=dict(zenoh),
        runtime=_runtime(raw.get("runtime")),
        raw=raw,
        source_text=source_text,
        source_path=source_path,
        arcos=arcos,
    )
    if formation.generated is not None:
        config = _generated_headings(config)
    check_initial_angles(config)
    return config


class _DuplicateKey(yaml.MarkedYAMLError):
    """A mapping names the same key twice (PyYAML would silently keep the last)."""


class _StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that rejects duplicate keys in a mapping (merge keys ``<<`` aside)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=deep)
                try:
                    first = seen.get(key)
                except TypeError:  # unhashable: the base class reports it
                    continue
                if first is not None:
                    raise _DuplicateKey(None, None, f"duplicate key {key!r} (first on line {first + 1})",
                                        key_node.start_mark)
                seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def read_config_text(path: str | Path) -> str:
    """The text of a configuration file; ConfigError (naming the path) if it cannot be read."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(str(path), "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(path), f"cannot read: {exc}") from None


def load_config(path: str | Path) -> FleetConfig:
    """Read and validate a YAML configuration file.

    Raises
    ------
    ConfigError
        for a missing or unreadable file, YAML syntax errors and duplicate keys (with the
        line), and every invalid field.
    """
    return load_config_text(read_config_text(path), str(Path(path)))


def load_config_text(text: str, source_path: str = "") -> FleetConfig:
    """Validate a configuration given as YAML text (what a file holds); ``source_path`` names it
    in messages (and in ``FleetConfig.source_path``) and is never opened.

    Raises
    ------
    ConfigError
        as :func:`load_config`, naming ``source_path`` for YAML errors.
    """
    where_from = source_path or "(text)"
    try:
        raw = yaml.load(text, Loader=_StrictLoader)  # a SafeLoader subclass: no arbitrary objects
    except _DuplicateKey as exc:
        mark = exc.problem_mark
        raise ConfigError(where_from, f"YAML error at line {mark.line + 1}, column {mark.column + 1}: "
                                      f"{exc.problem}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "unknown position"
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(where_from, f"YAML syntax error at {where}: {problem}") from None
    return parse_config(raw, text, source_path)
