"""Scenario files (TOML): the fleet, the path, localisation, teleop script, faults and run settings.

Every table and key is checked; an unknown key or a bad value raises :class:`ScenarioError` naming it
(``[mocap] rate_hz: must be > 0, got -5``). Parsing is pure: ``parse(dict)``; ``load(path)`` reads the
file. See ``deploy/scenarios/tb3_conga.toml`` for a commented example of every field.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from conga import site as sitelib
from conga.control import Gains
from conga.keys import check_id
from conga.kinds import KINDS as _KIND_REGISTRY
from conga.kinds import default_gains
from conga.path import Path as CongaPath
from conga.site import DeploySpec, LocalisationSpec, Ros2Spec, SimSpec, SiteSpec
from conga.tomlcheck import ScenarioError as ScenarioError
from conga.tomlcheck import choice as _choice
from conga.tomlcheck import keys as _keys
from conga.tomlcheck import num as _num
from conga.tomlcheck import table as _table
from conga.tomlcheck import xy as _xy

KINDS = tuple(_KIND_REGISTRY)
LAWS = ("paper", "frenet")
PROPAGATIONS = ("spatial", "time")
CLOCKS = ("lockstep", "realtime")
PROFILES = ("optical", "uwb")
# Fault kinds and the extra keys each takes (executed by the launcher, services/faults.py).
FAULT_PARAMS: dict[str, frozenset[str]] = {
    "kill_agent": frozenset(),
    "hang_agent": frozenset({"for_s"}),
    "restart_agent": frozenset(),
    "kill_coordinator": frozenset(),
    "restart_coordinator": frozenset(),
    "mocap_dropout": frozenset({"for_s"}),
    "mocap_delay": frozenset({"ms", "for_s"}),
    "garbage": frozenset({"key", "count", "seed"}),
    "stall": frozenset({"for_s"}),  # the robot's wheels blocked in the simulator (benchmarks)
}
FAULT_KINDS = tuple(FAULT_PARAMS)
_FAULT_NEEDS_ROBOT = {"kill_agent", "hang_agent", "restart_agent", "mocap_dropout", "stall"}


@dataclass(frozen=True, kw_only=True)
class RobotSpec:
    robot_id: str
    kind: str
    law: str
    gains: Gains
    driver: str = "sim"
    """How its agent reaches the base: "sim" (the simulated base) or "ros2" (a ROS 2 robot)."""
    namespace: str = ""
    """The robot's ROS 2 namespace (default ``/<id>``)."""
    endpoint: str | None = None
    """This robot's own Zenoh router for its ROS 2 topics (None: ``[ros2] endpoint``)."""


@dataclass(frozen=True, kw_only=True)
class FleetSpec:
    spacing_m: float
    speed_mps: float
    propagation: str = "spatial"
    d_min_m: float | None = None
    lead_max_m: float = 0.05
    clearance_m: float = 0.5
    """Distance every detour keeps from a lost robot's last known pose (centre to centre)."""
    close_rate_mps: float = 0.08
    """How fast a gap left by a lost robot closes; the line ahead slows for it (0: never)."""


@dataclass(frozen=True, kw_only=True)
class PathSpec:
    start_xy: tuple[float, float] = (0.0, 0.0)
    heading_rad: float = 0.0
    waypoints: tuple[tuple[float, float], ...] = ()
    replan: str = "bspline"
    goal_m: float = 2.0
    bend_m: float = 1.0


@dataclass(frozen=True, kw_only=True)
class MocapSpec:
    profile: str = "optical"
    rate_hz: float = 120.0
    noise_std_m: float = 0.001
    noise_std_rad: float = 0.002
    latency_ms: float = 3.0
    dropout_prob: float = 0.0
    outlier_prob: float = 0.0
    seed: int = 0


_PROFILE_DEFAULTS: dict[str, dict[str, float]] = {
    "optical": {"rate_hz": 120.0, "noise_std_m": 0.001, "noise_std_rad": 0.002, "latency_ms": 3.0},
    "uwb": {
        "rate_hz": 50.0,
        "noise_std_m": 0.1,
        "noise_std_rad": 0.05,
        "latency_ms": 10.0,
        "outlier_prob": 0.005,
    },
}


@dataclass(frozen=True, kw_only=True)
class TeleopStep:
    t_s: float
    kind: str  # "turn" | "speed" | "stop" | "resume" | "estop" | "release"
    value: float = 0.0


@dataclass(frozen=True, kw_only=True)
class FaultSpec:
    t_s: float
    kind: str
    robot_id: str = ""
    params: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class RunSpec:
    duration_s: float = 40.0
    clock: str = "lockstep"
    physics_hz: float = 240.0


@dataclass(frozen=True, kw_only=True)
class Scenario:
    name: str
    fleet: FleetSpec
    robots: tuple[RobotSpec, ...]
    path: PathSpec
    mocap: MocapSpec
    teleop: tuple[TeleopStep, ...]
    faults: tuple[FaultSpec, ...]
    run: RunSpec
    site: SiteSpec = field(default_factory=SiteSpec)
    ros2: Ros2Spec = field(default_factory=Ros2Spec)
    localisation: LocalisationSpec = field(default_factory=LocalisationSpec)
    sim: SimSpec = field(default_factory=SimSpec)
    deploy: DeploySpec = field(default_factory=DeploySpec)
    """Which computer runs what (``[[hosts]]``); empty: everything on one machine."""

    @property
    def simulated(self) -> bool:
        """Whether mocap_sim runs: simulated robots, or the simulator standing in for ROS 2 ones."""
        return self.sim.stand_in or all(r.driver == "sim" for r in self.robots)

    @property
    def robot_ids(self) -> tuple[str, ...]:
        return tuple(r.robot_id for r in self.robots)

    def robot(self, robot_id: str) -> RobotSpec:
        for r in self.robots:
            if r.robot_id == robot_id:
                return r
        known = ", ".join(self.robot_ids)
        raise ScenarioError(
            f"robot id {robot_id!r} is not in scenario {self.name!r}; known: {known}"
        )


def load(path: str | Path) -> Scenario:
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"scenario file not found: {p}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from exc
    return parse(data, name=p.stem)


def parse(data: Mapping[str, Any], *, name: str = "scenario") -> Scenario:
    _keys(
        "top level",
        data,
        {
            "name",
            "fleet",
            "robots",
            "path",
            "mocap",
            "teleop",
            "faults",
            "run",
            "site",
            "ros2",
            "localisation",
            "sim",
            "deploy",
            "hosts",
        },
    )
    name = str(data.get("name", name))
    fleet = _fleet(_table(data, "fleet", required=True))
    robots = _robots(data.get("robots"))
    path = _path(_table(data, "path"))
    mocap = _mocap(_table(data, "mocap"))
    teleop = _teleop(_table(data, "teleop"))
    faults = _faults(_table(data, "faults"), {r.robot_id for r in robots})
    run = _run(_table(data, "run"))
    site_spec = sitelib.site(_table(data, "site"))
    ros2_spec = sitelib.ros2(_table(data, "ros2"))
    loc = sitelib.localisation(_table(data, "localisation"), tuple(r.robot_id for r in robots))
    sim_spec = sitelib.sim(_table(data, "sim"))
    sitelib.check_drivers({r.robot_id: r.driver for r in robots}, loc, sim_spec)
    simulated = sim_spec.stand_in or all(r.driver == "sim" for r in robots)
    deploy_spec = sitelib.deploy(
        _table(data, "deploy"),
        data.get("hosts"),
        tuple(r.robot_id for r in robots),
        needs_localisation=loc.source != "sim",
        simulated=simulated,
    )
    return Scenario(
        name=name,
        fleet=fleet,
        robots=robots,
        path=path,
        mocap=mocap,
        teleop=teleop,
        faults=faults,
        run=run,
        site=site_spec,
        ros2=ros2_spec,
        localisation=loc,
        sim=sim_spec,
        deploy=deploy_spec,
    )


# --- tables -------------------------------------------------------------------------------------


def _fleet(t: Mapping[str, Any]) -> FleetSpec:
    where = "[fleet]"
    _keys(
        where,
        t,
        {
            "spacing_m",
            "speed_mps",
            "propagation",
            "d_min_m",
            "lead_max_m",
            "clearance_m",
            "close_rate_mps",
        },
    )
    spacing = _num(where, t, "spacing_m", required=True, gt=0)
    d_min = _num(where, t, "d_min_m", default=None, gt=0)
    if d_min is not None and d_min >= spacing:
        raise ScenarioError(f"{where} d_min_m: must be below spacing_m ({spacing}), got {d_min}")
    return FleetSpec(
        spacing_m=spacing,
        speed_mps=_num(where, t, "speed_mps", required=True, ge=0),
        propagation=_choice(where, t, "propagation", PROPAGATIONS, "spatial"),
        d_min_m=d_min,
        lead_max_m=_num(where, t, "lead_max_m", default=0.05, gt=0),
        clearance_m=_num(where, t, "clearance_m", default=0.5, gt=0),
        close_rate_mps=_num(where, t, "close_rate_mps", default=0.08, ge=0),
    )


def _robots(value: Any) -> tuple[RobotSpec, ...]:
    if not isinstance(value, list) or not value:
        raise ScenarioError("[[robots]]: need at least one robot (the first one leads)")
    kinds = {str(r.get("kind", "turtlebot3")) if isinstance(r, dict) else "" for r in value}
    out: list[RobotSpec] = []
    for i, r in enumerate(value):
        where = f"[[robots]] #{i}"
        if not isinstance(r, dict):
            raise ScenarioError(f"{where}: must be a table, got {r!r}")
        _keys(where, r, {"id", "kind", "law", "gains", "driver", "namespace", "endpoint"})
        rid = r.get("id")
        try:
            check_id(rid)
        except ValueError as exc:
            raise ScenarioError(f"{where} id: {exc}") from None
        kind = _choice(where, r, "kind", KINDS, "turtlebot3")
        gains = default_gains(kind, kinds)
        out.append(
            RobotSpec(
                robot_id=str(rid),
                kind=kind,
                law=_choice(where, r, "law", LAWS, "paper"),
                gains=_gains(where, r.get("gains"), gains),
                driver=_choice(where, r, "driver", sitelib.DRIVERS, "sim"),
                namespace=sitelib.namespace(where, r.get("namespace"), str(rid)),
                endpoint=sitelib.endpoint(where, r, "endpoint"),
            )
        )
    ids = [r.robot_id for r in out]
    dup = {x for x in ids if ids.count(x) > 1}
    if dup:
        raise ScenarioError(f"[[robots]]: duplicate robot ids: {sorted(dup)}")
    return tuple(out)


def _gains(where: str, value: Any, default: Gains) -> Gains:
    if value is None:
        return default
    if isinstance(value, list) and len(value) == 3:
        value = dict(zip(("lambda1", "lambda2", "lambda3"), value, strict=True))
    if not isinstance(value, dict):
        raise ScenarioError(f"{where} gains: use [l1, l2, l3] or {{lambda1=..}}, got {value!r}")
    sub = f"{where} gains"
    _keys(sub, value, {"lambda1", "lambda2", "lambda3"})
    return Gains(
        lambda1=_num(sub, value, "lambda1", default=default.lambda1, gt=0),
        lambda2=_num(sub, value, "lambda2", default=default.lambda2, gt=0),
        lambda3=_num(sub, value, "lambda3", default=default.lambda3, gt=0),
    )


def _path(t: Mapping[str, Any]) -> PathSpec:
    where = "[path]"
    _keys(where, t, {"start", "heading_rad", "waypoints", "replan", "goal_m", "bend_m"})
    start = _xy(where, "start", t.get("start", [0.0, 0.0]))
    wps = t.get("waypoints", [])
    if not isinstance(wps, list):
        raise ScenarioError(f"{where} waypoints: must be a list of [x, y], got {wps!r}")
    goal = _num(where, t, "goal_m", default=2.0, gt=0)
    bend = _num(where, t, "bend_m", default=min(1.0, goal), gt=0)
    if bend > goal:
        raise ScenarioError(f"{where} bend_m: must be <= goal_m ({goal}), got {bend}")
    return PathSpec(
        start_xy=start,
        heading_rad=_num(where, t, "heading_rad", default=0.0),
        waypoints=tuple(_xy(where, f"waypoints[{i}]", w) for i, w in enumerate(wps)),
        replan=_choice(where, t, "replan", ("bspline", "barycentric"), "bspline"),
        goal_m=goal,
        bend_m=bend,
    )


def _mocap(t: Mapping[str, Any]) -> MocapSpec:
    where = "[mocap]"
    _keys(
        where,
        t,
        {
            "profile",
            "rate_hz",
            "noise_std_m",
            "noise_std_rad",
            "latency_ms",
            "dropout_prob",
            "outlier_prob",
            "seed",
        },
    )
    profile = _choice(where, t, "profile", PROFILES, "optical")
    d = {"dropout_prob": 0.0, "outlier_prob": 0.0, **_PROFILE_DEFAULTS[profile]}
    seed = t.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ScenarioError(f"{where} seed: must be an integer >= 0, got {seed!r}")
    return MocapSpec(
        profile=profile,
        rate_hz=_num(where, t, "rate_hz", default=d["rate_hz"], gt=0, le=1000),
        noise_std_m=_num(where, t, "noise_std_m", default=d["noise_std_m"], ge=0),
        noise_std_rad=_num(where, t, "noise_std_rad", default=d["noise_std_rad"], ge=0),
        latency_ms=_num(where, t, "latency_ms", default=d["latency_ms"], ge=0, le=1000),
        dropout_prob=_num(where, t, "dropout_prob", default=d["dropout_prob"], ge=0, le=1),
        outlier_prob=_num(where, t, "outlier_prob", default=d["outlier_prob"], ge=0, le=1),
        seed=seed,
    )


def _teleop(t: Mapping[str, Any]) -> tuple[TeleopStep, ...]:
    where = "[teleop]"
    _keys(where, t, {"script"})
    script = t.get("script", [])
    if not isinstance(script, list):
        raise ScenarioError(f"{where} script: must be a list of tables, got {script!r}")
    steps: list[TeleopStep] = []
    for i, s in enumerate(script):
        sub = f"{where} script[{i}]"
        if not isinstance(s, dict):
            raise ScenarioError(f"{sub}: must be a table like {{t_s = 5, turn_rad = 0.3}}")
        _keys(sub, s, {"t_s", "turn_rad", "speed_mps", "stop", "resume", "estop", "release"})
        t_s = _num(sub, s, "t_s", required=True, ge=0)
        actions = [
            k for k in ("turn_rad", "speed_mps", "stop", "resume", "estop", "release") if k in s
        ]
        if len(actions) != 1:
            raise ScenarioError(
                f"{sub}: needs exactly one of turn_rad, speed_mps, stop, resume, estop, release"
            )
        (action,) = actions
        if action == "turn_rad":
            value = _num(sub, s, "turn_rad", required=True, gt=-math.pi, lt=math.pi)
            steps.append(TeleopStep(t_s=t_s, kind="turn", value=value))
        elif action == "speed_mps":
            steps.append(TeleopStep(t_s=t_s, kind="speed", value=_num(sub, s, action, ge=0)))
        else:
            if s[action] is not True:
                raise ScenarioError(f"{sub} {action}: must be true, got {s[action]!r}")
            steps.append(TeleopStep(t_s=t_s, kind=action))
    return tuple(sorted(steps, key=lambda st: st.t_s))


def _faults(t: Mapping[str, Any], robot_ids: set[str]) -> tuple[FaultSpec, ...]:
    where = "[faults]"
    _keys(where, t, {"events"})
    events = t.get("events", [])
    if not isinstance(events, list):
        raise ScenarioError(f"{where} events: must be a list of tables, got {events!r}")
    out: list[FaultSpec] = []
    for i, e in enumerate(events):
        sub = f"{where} events[{i}]"
        if not isinstance(e, dict):
            raise ScenarioError(f"{sub}: must be a table like {{t_s = 10, kind = 'kill_agent'}}")
        kind = _choice(sub, e, "kind", FAULT_KINDS, None)
        robot = e.get("robot", "")
        if robot and robot not in robot_ids:
            raise ScenarioError(
                f"{sub} robot: {robot!r} is not in [[robots]]; known: {', '.join(sorted(robot_ids))}"
            )
        params = {k: v for k, v in e.items() if k not in ("t_s", "kind", "robot")}
        _keys(f"{sub} ({kind})", params, set(FAULT_PARAMS[kind]))
        if kind in _FAULT_NEEDS_ROBOT and not robot:
            raise ScenarioError(f"{sub}: {kind} needs robot = <id>")
        for name in ("for_s", "ms", "count"):
            if name in params:
                _num(sub, params, name, gt=0)
        if kind == "mocap_delay" and "ms" not in params:
            raise ScenarioError(f"{sub}: mocap_delay needs ms = <delay>")
        out.append(
            FaultSpec(
                t_s=_num(sub, e, "t_s", required=True, ge=0),
                kind=kind,
                robot_id=robot,
                params=params,
            )
        )
    return tuple(sorted(out, key=lambda f: f.t_s))


def _run(t: Mapping[str, Any]) -> RunSpec:
    where = "[run]"
    _keys(where, t, {"duration_s", "clock", "physics_hz"})
    return RunSpec(
        duration_s=_num(where, t, "duration_s", default=40.0, gt=0),
        clock=_choice(where, t, "clock", CLOCKS, "lockstep"),
        physics_hz=_num(where, t, "physics_hz", default=240.0, gt=0, le=10000),
    )


# --- derived geometry ---------------------------------------------------------------------------

_BEHIND_MARGIN_M = 1.0


def initial_path(scenario: Scenario) -> tuple[CongaPath, float]:
    """The path at start-up and the leader's arc length on it.

    The robots stand at fixed arc-length intervals behind the leader (the paper's initial
    configuration) on a straight run that ends at ``[path] start`` with ``heading_rad``; the path
    goes on through the waypoints, or straight for ``goal_m`` if there are none.
    """
    spec = scenario.path
    back = (len(scenario.robots) - 1) * scenario.fleet.spacing_m + _BEHIND_MARGIN_M
    c, s = math.cos(spec.heading_rad), math.sin(spec.heading_rad)
    x0, y0 = spec.start_xy
    if not spec.waypoints:
        start = (x0 - back * c, y0 - back * s)
        return CongaPath.straight(start, spec.heading_rad, back + spec.goal_m), back
    behind = [(x0 - f * back * c, y0 - f * back * s) for f in (1.0, 0.75, 0.5, 0.25)]
    try:
        path = CongaPath.from_waypoints([*behind, (x0, y0), *spec.waypoints])
    except ValueError as exc:
        raise ScenarioError(f"[path] waypoints: {exc}") from exc
    return path, path.project((x0, y0), s_guess_m=back, window_m=0.5)
