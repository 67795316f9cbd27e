"""Bad configurations: one line naming the field, exit 2, nothing started, from every command.

``BAD`` holds distinct bad configuration files (YAML text): syntax and file-level errors,
unknown keys, wrong types, non-finite numbers, non-positive rates and durations, bad robot lists
and formation graphs, contradictory bounds, Assumption 1, bad performance functions, link
parameters out of range, and reference-velocity expressions that name unknown things or try to
run code. Each is checked three ways:

- ``load_config`` raises :class:`ConfigError` whose one-line message starts with the field path
  and says what was expected (``test_every_bad_config_names_its_field``);
- the ``main()`` of every command (fleet-controller, robot-agent, fleet-sim, fleet-stress, and
  fleet-log on a log carrying the configuration) returns 2 and prints exactly one line, no
  traceback (``test_every_command_rejects_every_bad_config``);
- a representative subset as real subprocesses, checking that nothing was started: no log, no
  output folder, no agent (``test_commands_as_processes``).

Cases already in tests/test_config.py are not repeated here; the README figure counts both
(``len(BAD)`` here plus the parametrised cases there).
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import REPO, lab_raw

from fleet.cli import controller as controller_cli
from fleet.cli import log as log_cli
from fleet.cli import sim as sim_cli
from fleet.cli import stress as stress_cli
from fleet.config import load_config, parse_config
from fleet.errors import ConfigError
from fleet.log.recorder import McapRecorder
from robot_agent import cli as agent_cli

# --------------------------------------------------------------------------- the cases


def _set(raw: dict, path: str, value: Any) -> dict:
    """Set ``a.b.0.c`` in a nested mapping/list (creating mappings on the way)."""
    node: Any = raw
    parts = path.split(".")
    for part in parts[:-1]:
        if isinstance(node, list):
            node = node[int(part)]
        else:
            node = node.setdefault(part, {})
    last = parts[-1]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return raw


def _drop(raw: dict, path: str) -> dict:
    node: Any = raw
    parts = path.split(".")
    for part in parts[:-1]:
        node = node[int(part)] if isinstance(node, list) else node[part]
    del node[parts[-1]]
    return raw


def lab_text(*changes: tuple[str, Any], drop: tuple[str, ...] = (), edit: Callable[[dict], Any] | None = None) -> str:
    """The lab configuration with ``(path, value)`` changes, as YAML text."""
    raw = lab_raw()
    for path, value in changes:
        _set(raw, path, value)
    for path in drop:
        _drop(raw, path)
    if edit is not None:
        edit(raw)
    return yaml.safe_dump(raw, sort_keys=False)


LAB_TEXT = lab_text()
PPC = "controller.fixed_time_ppc"
NAN, INF = math.nan, math.inf
FOUR_ROBOTS = [{"id": 1, "pose": [0.95, 0.6, 0.0]}, {"id": 2, "pose": [0.0, 0.0, 0.0]},
               {"id": 3, "pose": [0.75, -0.5, 0.0]}, {"id": 4, "pose": [0.2, 0.9, 0.0]}]


def _formation(edges, distances, robots=None) -> str:
    changes = [("formation", {"edges": edges, "distances": distances})]
    if robots is not None:
        changes.append(("robots", robots))
    return lab_text(*changes)


def _expr(vx: Any) -> str:
    return lab_text(("reference_velocity", [vx, "0.0"]))


#: (case id, YAML text or bytes, regex the one-line message must match from its start)
BAD: list[tuple[str, str | bytes, str]] = [
    # ---- file level: YAML syntax (with the line), not a mapping, empty, undecodable
    ("yaml-unclosed-flow", "name: x\nrobots: [\n  {id: 1, pose: [0, 0, 0]}\n", r".*YAML syntax error at line \d+"),
    ("yaml-mapping-in-scalar", "name: a: b\n", r".*YAML syntax error at line 1, column \d+"),
    ("yaml-tab-indent", "name: x\nrobots:\n\t- {id: 1}\n", r".*YAML syntax error at line 3"),
    ("yaml-unclosed-quote", LAB_TEXT + 'name: "open\n', r".*YAML syntax error at line \d+"),
    ("yaml-bad-indent", LAB_TEXT.replace("duration_s:", "  duration_s:", 1), r".*YAML syntax error at line \d+"),
    ("yaml-duplicate-key", LAB_TEXT + "rate_hz: 5.0\n", r".*YAML error at line \d+, column 1: duplicate key 'rate_hz' \(first on line \d+\)"),
    ("yaml-duplicate-nested-key", LAB_TEXT.replace("  law: fixed_time_ppc\n", "  law: fixed_time_ppc\n  law: distance_baseline\n"),
     r".*YAML error at line \d+.*duplicate key 'law'"),
    ("file-list", "- name: x\n- robots: []\n", r"^\(file\): expected a mapping, got list"),
    ("file-scalar", "just a string\n", r"^\(file\): expected a mapping, got str"),
    ("file-number", "42\n", r"^\(file\): expected a mapping, got int"),
    ("file-whitespace-only", "   \n\n", r"^\(file\): the configuration is empty"),
    ("file-comments-only", "# nothing here\n# at all\n", r"^\(file\): the configuration is empty"),
    ("file-null-document", "~\n", r"^\(file\): the configuration is empty"),
    ("file-not-utf8", b"name: \xff\xfe\x00bad\n", r".*cannot read"),
    ("file-required-robots", lab_text(drop=("robots",)), r"^robots: is required"),
    ("file-required-formation", lab_text(drop=("formation",)), r"^formation: is required"),
    # ---- unknown keys, with the closest key suggested
    ("unknown-top", lab_text(("rate_hx", 10.0)), r"^rate_hx: unknown key; did you mean 'rate_hz'\?"),
    ("unknown-top-fleetid", lab_text(("fleetid", "x")), r"^fleetid: unknown key; did you mean 'fleet_id'\?"),
    ("unknown-robot-key", lab_text(("robots.0.pos", [0, 0, 0])), r"^robots\[0\]\.pos: unknown key; did you mean 'pose'\?"),
    ("unknown-formation-key", lab_text(("formation.edge", [[1, 2]])), r"^formation\.edge: unknown key; did you mean 'edges'\?"),
    ("unknown-controller-key", lab_text(("controller.lawz", "x")), r"^controller\.lawz: unknown key; did you mean 'law'\?"),
    ("unknown-ppc-key", lab_text((f"{PPC}.sensing", 5.0)), rf"^{PPC}\.sensing: unknown key; did you mean 'sensing_range'\?"),
    ("unknown-beta-key", lab_text((f"{PPC}.beta.rates", 0.1)), rf"^{PPC}\.beta\.rates: unknown key; did you mean 'rate'\?"),
    ("unknown-baseline-key", lab_text(("controller.distance_baseline.kww", 1.0)), r"^controller\.distance_baseline\.kww: unknown key; did you mean 'kw'\?"),
    ("unknown-network-key", lab_text(("network.downlnk", {})), r"^network\.downlnk: unknown key.*'downlink'"),
    ("unknown-link-key", lab_text(("network.uplink.lost", 0.1)), r"^network\.uplink\.lost: unknown key.*'loss'"),
    ("unknown-model-key", lab_text(("robot_model", {"vmax": 1.0})), r"^robot_model\.vmax: unknown key.*'v_max'"),
    ("unknown-logging-key", lab_text(("logging.mcap_path", "x.mcap")), r"^logging\.mcap_path: unknown key; did you mean 'mcap'\?"),
    ("unknown-runtime-key", lab_text(("runtime.on_loss", "stop")), r"^runtime\.on_loss: unknown key; did you mean 'on_agent_loss'\?"),
    # ---- wrong types
    ("type-name-int", lab_text(("name", 5)), r"^name: expected a non-empty string \(got 5\)"),
    ("type-name-slash", lab_text(("name", "a/b")), r"^name: use letters, digits"),
    ("type-fleet-id-wildcard", lab_text(("fleet_id", "lab*")), r"^fleet_id: use letters, digits.*Zenoh key chunk.*\(got 'lab\*'\)"),
    ("type-fleet-id-empty", lab_text(("fleet_id", "")), r"^fleet_id: expected a non-empty string"),
    ("type-duration-string", lab_text(("duration_s", "65")), r"^duration_s: expected a number \(got '65'\)"),
    ("type-duration-bool", lab_text(("duration_s", True)), r"^duration_s: expected a number \(got True\)"),
    ("type-rate-list", lab_text(("rate_hz", [10])), r"^rate_hz: expected a number \(got \[10\]\)"),
    ("type-robots-mapping", lab_text(("robots", {"id": 1})), r"^robots: expected a non-empty list"),
    ("type-robots-empty", lab_text(("robots", [])), r"^robots: expected a non-empty list"),
    ("type-robot-not-mapping", lab_text(("robots.1", 7)), r"^robots\[1\]: expected a mapping, got int"),
    ("type-robot-id-string", lab_text(("robots.0.id", "1")), r"^robots\[0\]\.id: expected a positive integer \(got '1'\)"),
    ("type-robot-id-float", lab_text(("robots.0.id", 1.5)), r"^robots\[0\]\.id: expected a positive integer \(got 1\.5\)"),
    ("type-robot-id-bool", lab_text(("robots.0.id", True)), r"^robots\[0\]\.id: expected a positive integer \(got True\)"),
    ("type-pose-short", lab_text(("robots.0.pose", [0.0, 0.0])), r"^robots\[0\]\.pose: expected \[x, y, theta\]"),
    ("type-pose-string", lab_text(("robots.2.pose", "0 0 0")), r"^robots\[2\]\.pose: expected \[x, y, theta\]"),
    ("type-pose-item", lab_text(("robots.1.pose", [0.0, "north", 0.0])), r"^robots\[1\]\.pose\[1\]: expected a number"),
    ("type-formation-list", lab_text(("formation", [[1, 2]])), r"^formation: expected a mapping, got list"),
    ("type-edges-mapping", lab_text(("formation.edges", {"a": 1})), r"^formation\.edges: expected a non-empty list"),
    ("type-edge-triple", lab_text(("formation.edges.0", [1, 2, 3])), r"^formation\.edges\[0\]: expected \[id_i, id_j\]"),
    ("type-distances-scalar", lab_text(("formation.distances", 1.0)), r"^formation\.distances: expected a list of 3 distances"),
    ("type-distance-string", lab_text(("formation.distances.2", "one")), r"^formation\.distances\[2\]: expected a number"),
    ("type-controller-list", lab_text(("controller", ["fixed_time_ppc"])), r"^controller: expected a mapping, got list"),
    ("type-law-number", lab_text(("controller.law", 3)), r"^controller\.law: expected one of fixed_time_ppc, distance_baseline \(got 3\)"),
    ("type-k-string", lab_text((f"{PPC}.k", "1.0")), rf"^{PPC}\.k: expected a number \(got '1\.0'\)"),
    ("type-beta-string", lab_text((f"{PPC}.beta", "fast")), rf"^{PPC}\.beta: expected a mapping, got str"),
    ("type-network-list", lab_text(("network", [1])), r"^network: must be a mapping"),
    ("type-downlink-number", lab_text(("network.downlink", 0.1)), r"^network\.downlink: must be a mapping"),
    ("type-model-number", lab_text(("robot_model", 5)), r"^robot_model"),
    ("type-model-unknown", lab_text(("robot_model", "roomba")), r"^robot_model: unknown robot model \(valid: amigobot, ideal\) \(got 'roomba'\)"),
    ("type-reference-scalar", lab_text(("reference_velocity", "0.1")), r"^reference_velocity: expected \[vx, vy\]"),
    ("type-reference-three", lab_text(("reference_velocity", [0.1, 0.0, 0.0])), r"^reference_velocity: expected \[vx, vy\]"),
    ("type-zenoh-list", lab_text(("zenoh", ["tcp/127.0.0.1:7447"])), r"^zenoh: expected a mapping, got list"),
    ("type-runtime-list", lab_text(("runtime", ["stop"])), r"^runtime: expected a mapping, got list"),
    ("type-listen-not-endpoint", lab_text(("runtime.listen", ["localhost"])), r"^runtime\.listen: expected Zenoh endpoints"),
    ("type-policy-unknown", lab_text(("runtime.on_agent_loss", "ignore")), r"^runtime\.on_agent_loss: expected one of stop, continue"),
    ("type-breach-policy-unknown", lab_text(("runtime.on_breach", "halt")), r"^runtime\.on_breach: expected one of stop, hold, continue \(got 'halt'\)"),
    ("type-logging-list", lab_text(("logging", ["x.mcap"])), r"^logging: expected a mapping, got list"),
    ("type-mcap-number", lab_text(("logging.mcap", 5)), r"^logging\.mcap: expected a non-empty string \(got 5\)"),
    # ---- NaN and infinity
    ("nan-duration", lab_text(("duration_s", NAN)), r"^duration_s: expected a finite number \(got nan\)"),
    ("inf-rate", lab_text(("rate_hz", INF)), r"^rate_hz: expected a finite number \(got inf\)"),
    ("nan-pose", lab_text(("robots.0.pose.0", NAN)), r"^robots\[0\]\.pose\[0\]: expected a finite number"),
    ("inf-pose-heading", lab_text(("robots.2.pose.2", -INF)), r"^robots\[2\]\.pose\[2\]: expected a finite number"),
    ("inf-distance", lab_text(("formation.distances.1", INF)), r"^formation\.distances\[1\]: expected a finite number"),
    ("nan-k", lab_text((f"{PPC}.k", NAN)), rf"^{PPC}\.k: expected a finite number"),
    ("nan-k-per-edge", lab_text((f"{PPC}.k", [1.0, NAN, 1.0])), rf"^{PPC}\.k\[1\]: expected a finite number"),
    ("inf-mu", lab_text((f"{PPC}.mu", INF)), rf"^{PPC}\.mu: expected a finite number"),
    ("nan-sensing", lab_text((f"{PPC}.sensing_range", NAN)), rf"^{PPC}\.sensing_range: expected a finite number"),
    ("nan-beta-initial", lab_text((f"{PPC}.beta.initial", NAN)), rf"^{PPC}\.beta\.initial: expected a finite number"),
    ("inf-baseline-kw", lab_text(("controller.distance_baseline.kw", INF)), r"^controller\.distance_baseline\.kw: expected a finite number"),
    ("nan-loss", lab_text(("network.downlink.loss", NAN)), r"^network\.downlink\.loss: must be finite"),
    ("inf-delay", lab_text(("network.uplink.delay_ms", INF)), r"^network\.uplink\.delay_ms: must be finite"),
    ("inf-startup-timeout", lab_text(("runtime.startup_timeout_s", INF)), r"^runtime\.startup_timeout_s: expected a finite number"),
    ("nan-model-vmax", lab_text(("robot_model", {"v_max": NAN})), r"^robot_model\.v_max"),
    # ---- non-positive (or absurd) rates and durations
    ("duration-zero", lab_text(("duration_s", 0.0)), r"^duration_s: expected a positive number \(got 0\.0\)"),
    ("duration-negative", lab_text(("duration_s", -5)), r"^duration_s: expected a positive number \(got -5\)"),
    ("duration-huge", lab_text(("duration_s", 1e308)), r"^duration_s: expected at most 1e\+06 s"),
    ("rate-zero", lab_text(("rate_hz", 0)), r"^rate_hz: expected a positive number \(got 0\)"),
    ("rate-above-1000", lab_text(("rate_hz", 5000.0)), r"^rate_hz: expected at most 1000 Hz"),
    ("rate-below-watchdog", lab_text(("rate_hz", 0.25)), r"^rate_hz: the command period 1/rate_hz = 4 s must be shorter than the robot's watchdog_s = 2 s"),
    ("rate-tiny", lab_text(("rate_hz", 1e-300)), r"^rate_hz: the command period"),
    ("beta-rate-negative", lab_text((f"{PPC}.beta_theta.rate", -0.03)), rf"^{PPC}\.beta_theta\.rate: expected a positive number"),
    ("startup-timeout-zero", lab_text(("runtime.startup_timeout_s", 0)), r"^runtime\.startup_timeout_s: expected a positive number"),
    ("stop-timeout-zero", lab_text(("runtime.stop_timeout_s", 0)), r"^runtime\.stop_timeout_s: expected a positive number"),
    ("claim-window-negative", lab_text(("runtime.claim_window_s", -0.5)),
     r"^runtime\.claim_window_s: expected a positive number"),
    ("nice-below-range", lab_text(("runtime.nice", -21)), r"^runtime\.nice: expected an integer niceness from -20 to 19"),
    ("nice-fraction", lab_text(("runtime.nice", 1.5)), r"^runtime\.nice: expected an integer niceness"),
    ("nice-bool", lab_text(("runtime.nice", True)), r"^runtime\.nice: expected an integer niceness"),
    ("model-watchdog-zero", lab_text(("robot_model", {"watchdog_s": 0.0})), r"^robot_model\.watchdog_s"),
    ("model-report-period-negative", lab_text(("robot_model", {"report_period_s": -0.1})), r"^robot_model\.report_period_s"),
    ("mu-zero", lab_text((f"{PPC}.mu", 0)), rf"^{PPC}\.mu: expected a positive number"),
    ("k1w-negative-per-robot", lab_text((f"{PPC}.k1w", [1.0, -1.0, 1.0])), rf"^{PPC}\.k1w\[1\]: expected a positive number"),
    # ---- robots and the formation graph
    ("robots-duplicate-id", lab_text(("robots.2.id", 1)), r"^robots\[2\]\.id: duplicate robot id \(also robots\[0\]\) \(got 1\)"),
    ("robots-id-negative", lab_text(("robots.1.id", -2)), r"^robots\[1\]\.id: expected a positive integer \(got -2\)"),
    ("robots-id-too-big", lab_text(("robots.0.id", 2**70)), r"^robots\[0\]\.id: expected at most 2\*\*63 - 1"),
    ("edge-unknown-robot", lab_text(("formation.edges.2", [2, 7])), r"^formation\.edges\[2\]: names unknown robot 7; robots are \[1, 2, 3\]"),
    ("edge-string-id", lab_text(("formation.edges.0", ["1", "2"])), r"^formation\.edges\[0\]: names unknown robot '1'"),
    ("edge-self-loop", lab_text(("formation.edges.1", [3, 3])), r"^formation\.edges\[1\]: an edge joins two different robots"),
    ("edge-duplicate", lab_text(("formation.edges.2", [2, 1])), r"^formation\.edges\[2\]: duplicate edge"),
    ("edges-empty", lab_text(("formation.edges", [])), r"^formation\.edges: expected a non-empty list"),
    ("distances-too-few", lab_text(("formation.distances", [1.0, 1.0])), r"^formation\.distances: expected a list of 3 distances \(one per edge\) \(got 2\)"),
    ("distances-too-many", lab_text(("formation.distances", [1.0, 1.0, 1.0, 1.0])), r"^formation\.distances: expected a list of 3 distances .*\(got 4\)"),
    ("distance-zero", lab_text(("formation.distances.0", 0.0)), r"^formation\.distances\[0\]: expected a positive number"),
    ("distance-negative", lab_text(("formation.distances.2", -1.0)), r"^formation\.distances\[2\]: expected a positive number"),
    ("graph-tree", _formation([[1, 2], [2, 3]], [1.0, 1.0]), r"^formation\.edges.*2 edges for 3 robots"),
    ("graph-4-robots-flexible", _formation([[1, 2], [2, 3], [3, 4], [4, 1]], [1.0] * 4, FOUR_ROBOTS), r"^formation\.edges.*4 edges for 4 robots"),
    ("graph-k4-over-braced-plus-one", _formation([[1, 2], [1, 3], [1, 4], [2, 3], [2, 4], [3, 4], [4, 5]], [1.0] * 7,
                                                 FOUR_ROBOTS + [{"id": 5, "pose": [1.0, 1.5, 0.0]}]),
     r"^formation\.edges\[5\]: edge 5 over-braces the subgraph of vertices \[0, 1, 2, 3\].*\(robots \[1, 2, 3, 4\]\)"),
    ("graph-5-robots-too-few-edges", _formation([[1, 2], [1, 3], [2, 3], [2, 4], [3, 4]], [1.0] * 5,
                                                FOUR_ROBOTS + [{"id": 5, "pose": [2.0, 2.0, 0.0]}]),
     r"^formation\.edges: 5 edges for 5 robots: a minimally rigid graph in the plane has 2n-3 = 7"),
    ("distances-unrealisable", _formation([[1, 2], [1, 3], [2, 3]], [1.0, 0.5, 2.5]), r"^formation\.edges.*triangle inequality"),
    # collinear desired shapes (one distance the sum of the others): flat, so not infinitesimally
    # rigid; before fleet/rigidity.py's relative rank tolerance these passed as rank 3
    ("distances-collinear-robot-3-between", _formation([[1, 2], [1, 3], [2, 3]], [2.0, 1.0, 1.0]),
     r"^formation\.edges: the desired shape is not infinitesimally rigid: rank R\(p\*\) = 2, expected 3"),
    ("distances-collinear-robot-1-between", _formation([[1, 2], [1, 3], [2, 3]], [1.0, 0.5, 1.5]),
     r"^formation\.edges: the desired shape is not infinitesimally rigid"),
    # ---- contradictory bounds
    ("safe-equals-desired", lab_text((f"{PPC}.safe_distance", 1.0)), rf"^{PPC}\.safe_distance: must be below the desired distance 1 m"),
    ("safe-above-desired-one-edge", lab_text((f"{PPC}.safe_distance", [0.6, 0.6, 1.2])), rf"^{PPC}\.safe_distance: must be below the desired distance 1 m of edge \[2, 3\]"),
    ("desired-equals-sensing", lab_text((f"{PPC}.sensing_range", 1.0)), r"^formation\.distances\[0\]: desired distance must be below the sensing range 1 m"),
    ("desired-above-sensing-one-edge", lab_text((f"{PPC}.sensing_range", [5.0, 0.9, 5.0])), r"^formation\.distances\[1\]: desired distance must be below the sensing range 0\.9 m"),
    ("theta-max-above-half-pi", lab_text((f"{PPC}.theta_max", 1.6)), rf"^{PPC}\.theta_max: must be at most pi/2"),
    ("k-per-edge-length", lab_text((f"{PPC}.k", [1.0, 1.0])), rf"^{PPC}\.k: expected one number or 3 \(one per edge\), got 2"),
    ("k2w-per-robot-length", lab_text((f"{PPC}.k2w", [0.1] * 4)), rf"^{PPC}\.k2w: expected one number or 3 \(one per robot\), got 4"),
    # ---- Assumption 1: initial distances inside (safe, sensing), initial angles inside theta_max
    ("assumption1-too-close", lab_text(("robots.0.pose", [0.3, 0.2, 0.0])), r"^robots: Assumption 1: initial distance of robots 1 and 2 is 0\.3606 m"),
    ("assumption1-too-far", lab_text(("robots.2.pose", [9.0, -0.5, 0.0])), r"^robots: Assumption 1: initial distance of robots 1 and 3 .* sensing range 5"),
    ("assumption1-angle-robot-3", lab_text(("robots.2.pose.2", 3.0)), r"^robots\[2\]\.pose: Assumption 1: initial angle error"),
    ("assumption1-angle-robot-1", lab_text(("robots.0.pose.2", -2.6)), r"^robots\[0\]\.pose: Assumption 1: initial angle error"),
    # ---- performance functions
    ("beta-final-above-initial", lab_text((f"{PPC}.beta", {"initial": 0.5, "final": 0.8, "rate": 0.1})), rf"^{PPC}\.beta\.final: must be below initial \(0\.5\) \(got 0\.8\)"),
    ("beta-final-equals-initial", lab_text((f"{PPC}.beta_theta", {"initial": 1.0, "final": 1.0, "rate": 0.1})), rf"^{PPC}\.beta_theta\.final: must be below initial"),
    ("beta-final-zero", lab_text((f"{PPC}.beta.final", 0.0)), rf"^{PPC}\.beta\.final: expected a positive number"),
    ("beta-initial-negative", lab_text((f"{PPC}.beta.initial", -1.0)), rf"^{PPC}\.beta\.initial: expected a positive number"),
    ("beta-rate-zero", lab_text((f"{PPC}.beta_theta.rate", 0)), rf"^{PPC}\.beta_theta\.rate: expected a positive number"),
    # ---- link parameters out of range
    ("loss-above-one", lab_text(("network.uplink.loss", 1.01)), r"^network\.uplink\.loss"),
    ("loss-negative", lab_text(("network.downlink.loss", -0.1)), r"^network\.downlink\.loss"),
    ("delay-negative", lab_text(("network.downlink.delay_ms", -1)), r"^network\.downlink\.delay_ms: must be >= 0"),
    ("jitter-negative", lab_text(("network.uplink.jitter_ms", -5)), r"^network\.uplink\.jitter_ms: must be >= 0"),
    ("seed-negative", lab_text(("network.seed", -1)), r"^network\.seed: must be a non-negative integer"),
    ("seed-float", lab_text(("network.seed", 1.5)), r"^network\.seed: must be a non-negative integer"),
    ("profile-unknown", lab_text(("network.profile", "wifi-awful")), r"^network\.profile: unknown profile"),
    ("link-per-robot-bad-id", lab_text(("network.robots", {"abc": {}})), r"^network\.robots\.abc: robot id must be a positive integer"),
    ("link-per-robot-loss", lab_text(("network.robots", {2: {"downlink": {"loss": 2.0}}})), r"^network\.robots\.2\.downlink\.loss"),
    # ---- ARCOS robots: the per-robot link spec and the robot_model.arcos block
    ("arcos-link-kind", lab_text(("robots.0.arcos", "udp:127.0.0.1:8101")), r"^robots\[0\]\.arcos: unknown link kind 'udp'"),
    ("arcos-link-no-port", lab_text(("robots.1.arcos", "tcp:127.0.0.1")), r"^robots\[1\]\.arcos: expected tcp:HOST:PORT"),
    ("arcos-link-port-zero", lab_text(("robots.1.arcos", "tcp:127.0.0.1:0")), r"^robots\[1\]\.arcos: port must be 1\.\.65535"),
    ("arcos-link-baud", lab_text(("robots.2.arcos", "serial:/dev/ttyUSB0@1234")), r"^robots\[2\]\.arcos: baud must be one of 9600"),
    ("arcos-link-not-string", lab_text(("robots.0.arcos", 8101)), r"^robots\[0\]\.arcos: expected tcp:HOST:PORT or serial:DEVICE\[@BAUD\] \(got 8101\)"),
    ("arcos-link-shared", lab_text(("robots.0.arcos", "serial:/dev/ttyUSB0"), ("robots.2.arcos", "serial:/dev/ttyUSB0@38400")),
     r"^robots\[2\]\.arcos: the same robot link as robots\[0\]"),
    ("arcos-emulate-without-link", lab_text(("robots.0.emulate_network", True)), r"^robots\[0\]\.emulate_network: only for a robot with an arcos: link"),
    ("arcos-emulate-not-bool", lab_text(("robots.0.arcos", "tcp:10.0.0.7:8101"), ("robots.0.emulate_network", "yes")),
     r"^robots\[0\]\.emulate_network: expected true or false \(got 'yes'\)"),
    ("arcos-unknown-key", lab_text(("robot_model", {"arcos": {"dist_conv": 1.0}})), r"^robot_model\.arcos\.dist_conv: unknown key; did you mean 'dist_conv_factor'\?"),
    ("arcos-not-mapping", lab_text(("robot_model", {"arcos": 5})), r"^robot_model\.arcos: must be a mapping of ARCOS parameters \(got 5\)"),
    ("arcos-conv-zero", lab_text(("robot_model", {"v_max": 0.7, "arcos": {"vel_conv_factor": 0}})), r"^robot_model\.arcos\.vel_conv_factor"),
    ("arcos-battery-high", lab_text(("robot_model", {"arcos": {"battery_v": 30}})), r"^robot_model\.arcos\.battery_v: must be <= 25\.5"),
    ("arcos-name-empty", lab_text(("robot_model", {"arcos": {"robot_name": ""}})), r"^robot_model\.arcos\.robot_name: must be 1\.\.64 printable ASCII"),
    # ---- the rigidity monitor (a summary flag: lambda_min(R R^T) below a fraction of its start)
    ("rigidity-fraction-one", lab_text(("controller.rigidity_monitor.min_fraction", 1.0)),
     r"^controller\.rigidity_monitor\.min_fraction: expected a number between 0 and 1 \(exclusive\) \(got 1\.0\)"),
    ("rigidity-fraction-zero", lab_text(("controller.rigidity_monitor.min_fraction", 0)),
     r"^controller\.rigidity_monitor\.min_fraction: expected a number between 0 and 1"),
    ("rigidity-fraction-string", lab_text(("controller.rigidity_monitor.min_fraction", "half")),
     r"^controller\.rigidity_monitor\.min_fraction: expected a number between 0 and 1 \(exclusive\) \(got 'half'\)"),
    ("rigidity-fraction-nan", lab_text(("controller.rigidity_monitor.min_fraction", NAN)),
     r"^controller\.rigidity_monitor\.min_fraction: expected a number between 0 and 1"),
    ("rigidity-unknown-key", lab_text(("controller.rigidity_monitor.fraction", 0.5)),
     r"^controller\.rigidity_monitor\.fraction: unknown key; did you mean 'min_fraction'\?"),
    ("rigidity-not-mapping", lab_text(("controller.rigidity_monitor", 0.5)),
     r"^controller\.rigidity_monitor: expected a mapping \{min_fraction\} \(got 0\.5\)"),
    # ---- reference-velocity expressions: unknown names, code, values that are not finite
    ("expr-unknown-name", _expr("0.1*cos(w*t)"), r"^reference_velocity\[0\]: unknown name 'w'"),
    ("expr-unknown-function", _expr("sinh(t)"), r"^reference_velocity\[0\]: function 'sinh' is not allowed; allowed: sin"),
    ("expr-import", _expr("__import__('os').system('touch /tmp/pwned')"), r"^reference_velocity\[0\]: .*not allowed"),
    ("expr-eval", _expr("eval('1')"), r"^reference_velocity\[0\]: function 'eval' is not allowed"),
    ("expr-exec", _expr("exec('import os')"), r"^reference_velocity\[0\]: function 'exec' is not allowed"),
    ("expr-open", _expr("open('/etc/passwd')"), r"^reference_velocity\[0\]: function 'open' is not allowed"),
    ("expr-attribute", _expr("t.__class__"), r"^reference_velocity\[0\]: Attribute is not allowed"),
    ("expr-dunder-chain", _expr("().__class__.__bases__[0].__subclasses__()"), r"^reference_velocity\[0\]: .*not allowed"),
    ("expr-lambda", _expr("(lambda: 1)()"), r"^reference_velocity\[0\]: function 'lambda: 1' is not allowed"),
    ("expr-comprehension", _expr("[t for t in (1,)]"), r"^reference_velocity\[0\]: ListComp is not allowed"),
    ("expr-subscript", _expr("(1, 2)[0]"), r"^reference_velocity\[0\]: Subscript is not allowed"),
    ("expr-string", _expr("'fast'"), r"^reference_velocity\[0\]: Constant is not allowed"),
    ("expr-walrus", _expr("(a := 1)"), r"^reference_velocity\[0\]: NamedExpr is not allowed"),
    ("expr-keyword-arg", _expr("sin(x=t)"), r"^reference_velocity\[0\]: sin\(\) takes exactly one argument"),
    ("expr-syntax", _expr("0.1*"), r"^reference_velocity\[0\]: syntax error in '0\.1\*'"),
    ("expr-too-long", _expr("+".join(["t"] * 300)), r"^reference_velocity\[0\]: expression longer than 500 characters"),
    ("expr-bool", _expr(True), r"^reference_velocity\[0\]: expected a number or an expression string, got bool"),
    ("expr-division-by-zero", _expr("1/t"), r"^reference_velocity\[0\]: '1/t' cannot be evaluated at t=0"),
    ("expr-log-domain", _expr("log(t - 1)"), r"^reference_velocity\[0\]: 'log\(t - 1\)' cannot be evaluated at t=0"),
    ("expr-overflow", _expr("10**400"), r"^reference_velocity\[0\]: '10\*\*400' cannot be evaluated at t=0"),
    ("expr-inf-later", _expr("exp(1000*t)"), r"^reference_velocity\[0\]: 'exp\(1000\*t\)' or its derivative is not finite at t = \d"),
    ("expr-pole-later", lab_text(("reference_velocity", ["0.1", "1/(t - 6.5)"])), r"^reference_velocity\[1\]: '1/\(t - 6\.5\)' or its derivative is not finite at t = 6\.5 s"),
]

IDS = [case for case, _, _ in BAD]
assert len(set(IDS)) == len(IDS), "case ids must be unique"
assert len({text for _, text, _ in BAD}) == len(BAD), "every case must be a distinct file"


def _write(directory: Path, case: str, text: str | bytes) -> Path:
    path = directory / f"{case}.yaml"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def _single_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    assert "Traceback" not in text, text
    return lines[0]


# --------------------------------------------------------------------------- in-process


def test_lab_text_is_valid():
    """The base every case mutates is itself valid (so each case fails for its own reason)."""
    parse_config(yaml.safe_load(LAB_TEXT))


@pytest.mark.parametrize("case, text, match", BAD, ids=IDS)
def test_every_bad_config_names_its_field(tmp_path, case, text, match):
    path = _write(tmp_path, case, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert "\n" not in message, message
    assert re.match(match, message), f"{message!r} does not match {match!r}"
    if message.startswith(str(path)):  # file-level errors name the file, then where in it
        assert ": " in message[len(str(path)):]


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(ConfigError, match=r"missing\.yaml: file not found"):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match=r": cannot read"):
        load_config(tmp_path)  # a directory


# --------------------------------------------------------------------------- every command


def _log_with_config(directory: Path, case: str, text: str | bytes) -> Path:
    """A minimal fleet log carrying ``text`` as its configuration (what fleet-log reads)."""
    path = directory / f"{case}.mcap"
    body = text.decode("utf-8", errors="replace") if isinstance(text, bytes) else text
    with McapRecorder(path, metadata={"mode": "realtime"}, config_text=body):
        pass
    return path


def _commands(directory: Path) -> dict[str, Callable[[Path], list[str]]]:
    out = str(directory / "out")
    return {
        "fleet-controller": lambda p: ["--config", str(p), "--log", str(directory / "run.mcap"), "--quiet"],
        "robot-agent": lambda p: ["--config", str(p), "--id", "1"],
        "fleet-sim": lambda p: ["--config", str(p), "--out", out, "--quiet"],
        "fleet-stress": lambda p: ["--config", str(p), "--latency-ms", "0", "--loss", "0", "--seeds", "1",
                                   "--jobs", "1", "--out", out, "--quiet"],
        "fleet-log": lambda p: ["--quiet", "summary", str(p)],
    }


MAINS = {"fleet-controller": controller_cli.main, "robot-agent": agent_cli.main, "fleet-sim": sim_cli.main,
         "fleet-stress": stress_cli.main, "fleet-log": log_cli.main}
#: Errors only reading a file can have: an attachment is text already (no encoding error), and a
#: controller never attaches a configuration with duplicate keys (it refused to start on it).
_FILE_ONLY = {"file-not-utf8", "yaml-duplicate-key", "yaml-duplicate-nested-key"}


@pytest.mark.parametrize("command", list(MAINS))
def test_every_command_rejects_every_bad_config(tmp_path, capsys, monkeypatch, command):
    """Exit 2 and exactly one line on stderr naming the field, for every case; nothing written."""
    monkeypatch.chdir(tmp_path)
    argv_of = _commands(tmp_path)[command]
    main = MAINS[command]
    for case, text, match in BAD:
        if command == "fleet-log" and case in _FILE_ONLY:
            continue
        path = _write(tmp_path, case, text)
        target = _log_with_config(tmp_path, case, text) if command == "fleet-log" else path
        code = main(argv_of(target))
        captured = capsys.readouterr()
        assert code == 2, (case, captured.err)
        line = _single_line(captured.err)
        assert line.startswith(f"{command}: "), (case, line)
        if command == "fleet-log":
            assert "config.yaml attachment" in line, (case, line)
        else:
            detail = re.sub(r"^[\w-]+: (error: )?", "", line)
            assert re.match(match, detail), (case, line, match)
        assert captured.out == "", (case, captured.out)
    assert not (tmp_path / "out").exists() and not (tmp_path / "run.mcap").exists()
    assert not (tmp_path / "logs").exists()


# --------------------------------------------------------------------------- as processes

#: (command, case): each command once, the controller and the agent on several kinds of error.
PROCESS_CASES = [
    ("fleet-controller", "yaml-unclosed-flow"), ("fleet-controller", "unknown-ppc-key"),
    ("fleet-controller", "assumption1-too-close"), ("robot-agent", "expr-import"), ("robot-agent", "loss-above-one"),
    ("fleet-sim", "graph-tree"), ("fleet-stress", "safe-equals-desired"), ("fleet-log", "beta-final-above-initial"),
]

_MODULES = {"fleet-controller": "fleet.cli.controller", "robot-agent": "robot_agent.cli", "fleet-sim": "fleet.cli.sim",
            "fleet-stress": "fleet.cli.stress", "fleet-log": "fleet.cli.log"}


@pytest.mark.process
def test_commands_as_processes(tmp_path):
    """Real interpreters, all at once: exit 2, one line on stderr, nothing on stdout, nothing
    started (no log, no output folder, no robot-agent child, nothing under logs/)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    by_case = {case: (text, match) for case, text, match in BAD}
    procs = []
    for k, (command, case) in enumerate(PROCESS_CASES):
        work = tmp_path / f"{k}-{command}-{case}"
        work.mkdir()
        text, match = by_case[case]
        path = _write(work, case, text)
        target = _log_with_config(work, case, text) if command == "fleet-log" else path
        argv = _commands(work)[command](target)
        procs.append((command, case, match, work, subprocess.Popen(
            [sys.executable, "-m", _MODULES[command], *argv], cwd=work, env=env, stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
    for command, case, match, work, proc in procs:
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, (command, case, err)
        line = _single_line(err)
        assert out == "", (command, case, out)
        if command != "fleet-log":
            assert re.match(match, re.sub(r"^[\w-]+: (error: )?", "", line)), (command, case, line)
        left = sorted(p.name for p in work.iterdir())
        assert left == sorted({f"{case}.yaml", f"{case}.mcap"} & set(left)), (command, case, left)
