"""The real-world tables of a scenario (a *site file* is a scenario with them): where robots may
be, how ROS 2 robots are reached, where the localisation comes from, and whether the simulator
stands in for the real world.

``[site] bounds_m``: the area robots can be in (a measurement outside is not believed).
``[ros2]``: ``distro`` (jazzy | humble), ``transport`` (rmw_zenoh | bridge), ``domain_id``, and an
optional ``endpoint`` (the robots' Zenoh router, e.g. rmw_zenohd; default: the fleet's bus).
``[localisation]``: ``source`` (sim | ros2 | motioncapture); ros2: ``topic`` (a NamedPoseArray,
default ``/poses``) or ``pose_topic`` (one PoseStamped per body, e.g. ``/{name}/pose``),
``endpoint``; motioncapture: ``system`` (optitrack | vicon | qualisys | vrpn | mock), ``host``,
``options`` (more connection options, strings); both: ``bodies`` (robot id -> body name, default
the id), ``offset_m`` / ``rotation_rad`` (the mocap world to the fleet's plane: rotated, then
shifted), ``rate_hz``, ``latency_ms`` (a system without timestamps: subtracted from arrival),
``see_timeout_s`` (the launch refuses a robot not seen this long).
``[sim] stand_in``: the simulator plays the real world for ``ros2`` robots (their cmd_vel in,
odom out, on the ROS 2 wire) and, with a ``ros2`` localisation, publishes ``/poses``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from conga.keys import is_valid_id
from conga.tomlcheck import ScenarioError, choice, keys, num, xy

SOURCES = ("sim", "ros2", "motioncapture")
SYSTEMS = ("optitrack", "vicon", "qualisys", "vrpn", "mock")
DISTROS = ("jazzy", "humble")
TRANSPORTS = ("rmw_zenoh", "bridge")
DRIVERS = ("sim", "ros2")


@dataclass(frozen=True, kw_only=True)
class SiteSpec:
    bounds_m: tuple[float, float, float, float] = (-100.0, -100.0, 100.0, 100.0)
    """Where robots can be (x_min, y_min, x_max, y_max): a measurement outside is not believed."""


@dataclass(frozen=True, kw_only=True)
class Ros2Spec:
    distro: str = "jazzy"
    transport: str = "rmw_zenoh"
    domain_id: int = 0
    endpoint: str | None = None
    """The robots' Zenoh router (None: their topics travel on the fleet's bus)."""


@dataclass(frozen=True, kw_only=True)
class LocalisationSpec:
    source: str = "sim"
    topic: str = "/poses"
    pose_topic: str | None = None
    endpoint: str | None = None
    system: str = "mock"
    host: str = ""
    options: Mapping[str, str] = field(default_factory=dict)
    bodies: Mapping[str, str] = field(default_factory=dict)
    """Robot id -> the body's name in the motion-capture system (default: the id)."""
    offset_m: tuple[float, float] = (0.0, 0.0)
    rotation_rad: float = 0.0
    rate_hz: float = 120.0
    latency_ms: float = 0.0
    see_timeout_s: float = 2.0

    def body_of(self, robot_id: str) -> str:
        return self.bodies.get(robot_id, robot_id)


@dataclass(frozen=True, kw_only=True)
class SimSpec:
    stand_in: bool = False


def site(t: Mapping[str, Any]) -> SiteSpec:
    where = "[site]"
    keys(where, t, {"bounds_m"})
    if "bounds_m" not in t:
        return SiteSpec()
    b = t["bounds_m"]
    ok = isinstance(b, list) and len(b) == 4
    ok = ok and all(not isinstance(v, bool) and isinstance(v, int | float) for v in b)
    ok = ok and all(math.isfinite(v) for v in b) and b[0] < b[2] and b[1] < b[3]
    if not ok:
        raise ScenarioError(
            f"{where} bounds_m: must be [x_min, y_min, x_max, y_max] with x_min < x_max and "
            f"y_min < y_max, got {b!r}"
        )
    return SiteSpec(bounds_m=(float(b[0]), float(b[1]), float(b[2]), float(b[3])))


def endpoint(where: str, t: Mapping[str, Any], key: str) -> str | None:
    value = t.get(key)
    if value is None:
        return None
    ok = isinstance(value, str) and value.split("/", 1)[0] in ("tcp", "tls", "udp", "quic")
    if not ok or ":" not in value:
        raise ScenarioError(
            f'{where} {key}: must be a Zenoh endpoint like "tcp/192.168.1.20:7447", got {value!r}'
        )
    return str(value)


def _topic(where: str, t: Mapping[str, Any], key: str, default: str | None) -> str | None:
    value = t.get(key, default)
    if value is None:
        return None
    if not isinstance(value, str) or not value.startswith("/") or "//" in value or " " in value:
        raise ScenarioError(
            f"{where} {key}: must be an absolute ROS 2 topic like /poses, got {value!r}"
        )
    return value


def ros2(t: Mapping[str, Any]) -> Ros2Spec:
    where = "[ros2]"
    keys(where, t, {"distro", "transport", "domain_id", "endpoint"})
    domain = num(where, t, "domain_id", default=0, ge=0, le=232)
    if domain != int(domain):
        raise ScenarioError(f"{where} domain_id: must be an integer, got {domain}")
    return Ros2Spec(
        distro=choice(where, t, "distro", DISTROS, "jazzy"),
        transport=choice(where, t, "transport", TRANSPORTS, "rmw_zenoh"),
        domain_id=int(domain),
        endpoint=endpoint(where, t, "endpoint"),
    )


def localisation(t: Mapping[str, Any], robot_ids: tuple[str, ...]) -> LocalisationSpec:
    where = "[localisation]"
    keys(
        where,
        t,
        {
            "source", "topic", "pose_topic", "endpoint", "system", "host", "options", "bodies",
            "offset_m", "rotation_rad", "rate_hz", "latency_ms", "see_timeout_s",
        },
    )  # fmt: skip
    source = choice(where, t, "source", SOURCES, "sim")
    bodies = t.get("bodies", {})
    if not isinstance(bodies, dict):
        raise ScenarioError(
            f"{where} bodies: must be a table robot id -> body name, got {bodies!r}"
        )
    for rid, name in bodies.items():
        if rid not in robot_ids:
            raise ScenarioError(
                f"{where} bodies: {rid!r} is not in [[robots]]; known: {', '.join(robot_ids)}"
            )
        if not isinstance(name, str) or not name:
            raise ScenarioError(f"{where} bodies.{rid}: must be a body name, got {name!r}")
    names = list(bodies.values())
    if len(set(names)) != len(names):
        raise ScenarioError(f"{where} bodies: two robots share a body name: {sorted(names)}")
    options = t.get("options", {})
    if not isinstance(options, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in options.items()
    ):
        raise ScenarioError(f"{where} options: must be a table of strings, got {options!r}")
    pose_topic = _topic(where, t, "pose_topic", None)
    if pose_topic is not None and "{name}" not in pose_topic:
        raise ScenarioError(
            f"{where} pose_topic: must contain {{name}} (one topic per body), got {pose_topic!r}"
        )
    host = t.get("host", "")
    if not isinstance(host, str):
        raise ScenarioError(f"{where} host: must be a host name or address, got {host!r}")
    system = choice(where, t, "system", SYSTEMS, "mock")
    if source == "motioncapture" and system != "mock" and not host:
        raise ScenarioError(f'{where} host: the {system} system needs host = "<address>"')
    return LocalisationSpec(
        source=source,
        topic=_topic(where, t, "topic", "/poses") or "/poses",
        pose_topic=pose_topic,
        endpoint=endpoint(where, t, "endpoint"),
        system=system,
        host=host,
        options=dict(options),
        bodies=dict(bodies),
        offset_m=xy(where, "offset_m", t.get("offset_m", [0.0, 0.0])),
        rotation_rad=num(where, t, "rotation_rad", default=0.0, ge=-math.pi, le=math.pi),
        rate_hz=num(where, t, "rate_hz", default=120.0, gt=0, le=1000),
        latency_ms=num(where, t, "latency_ms", default=0.0, ge=0, le=1000),
        see_timeout_s=num(where, t, "see_timeout_s", default=2.0, gt=0, le=60),
    )


def sim(t: Mapping[str, Any]) -> SimSpec:
    where = "[sim]"
    keys(where, t, {"stand_in"})
    stand_in = t.get("stand_in", False)
    if not isinstance(stand_in, bool):
        raise ScenarioError(f"{where} stand_in: must be true or false, got {stand_in!r}")
    return SimSpec(stand_in=stand_in)


def namespace(where: str, value: Any, robot_id: str) -> str:
    ns = f"/{robot_id}" if value is None else value
    ok = isinstance(ns, str) and ns.startswith("/") and "//" not in ns and " " not in ns
    ok = ok and all(is_valid_id(p) for p in ns.strip("/").split("/") if p)
    if not ok:
        raise ScenarioError(f"{where} namespace: must be a ROS 2 namespace like /tb1, got {ns!r}")
    return str(ns)


def check_drivers(drivers: Mapping[str, str], loc: LocalisationSpec, sim_spec: SimSpec) -> None:
    """The combinations a site can run: every robot simulated, or every robot a ROS 2 one (real,
    or the simulator standing in for it when asked)."""
    ros = sorted(rid for rid, d in drivers.items() if d == "ros2")
    simulated = sorted(rid for rid, d in drivers.items() if d == "sim")
    if ros and simulated:
        raise ScenarioError(
            f"[[robots]] driver: robots {simulated} are simulated and {ros} are ROS 2 robots; a "
            'site runs one or the other (make every robot driver = "ros2" and set '
            "[sim] stand_in = true to simulate them on the ROS 2 wire)"
        )
    if ros and loc.source == "sim" and not sim_spec.stand_in:
        raise ScenarioError(
            f"[localisation] source: robots {ros} are ROS 2 robots but the localisation is the "
            'simulator\'s; use source = "ros2" or "motioncapture" (or [sim] stand_in = true)'
        )
    if simulated and loc.source != "sim":
        raise ScenarioError(
            f"[localisation] source = {loc.source!r}: simulated robots ({simulated}) are only "
            'seen by the simulator; use source = "sim", or driver = "ros2" for real robots'
        )
    if sim_spec.stand_in and not ros:
        raise ScenarioError(
            "[sim] stand_in: the simulator stands in for ROS 2 robots, and no robot has "
            'driver = "ros2"'
        )


SERVICES = ("router", "coordinator", "teleop", "viewer", "localisation", "sim")


@dataclass(frozen=True, kw_only=True)
class HostSpec:
    """One computer of a site: its name, the address the others reach it at, what runs on it."""

    name: str
    address: str
    services: tuple[str, ...] = ()
    robots: tuple[str, ...] = ()
    """Robots whose agents run here (on the robot's own computer, next to its ROS 2 base)."""


@dataclass(frozen=True, kw_only=True)
class DeploySpec:
    router_port: int = 7447
    secure: bool = True
    """Mutual TLS on every link and access control on the router (``conga certs``, ``deploy``)."""
    user: str = "conga"
    install_dir: str = "/opt/robot-conga"
    tcp_rto_min_ms: float = 20.0
    """The floor of TCP's retransmission timeout on every host of the site (Linux's own is
    200 ms). A lost segment on a robot's link stalls everything behind it until it is sent again:
    at Linux's floor, 5 % loss stalled a stream past an agent's 250 ms watchdog every 6 s or so
    (:func:`conga.hostplan.sysctl_text`); above the floor the timeout still follows the measured
    round trip."""
    hosts: tuple[HostSpec, ...] = ()

    def host_of(self, service: str) -> HostSpec | None:
        return next((h for h in self.hosts if service in h.services), None)

    def host_of_robot(self, robot_id: str) -> HostSpec | None:
        return next((h for h in self.hosts if robot_id in h.robots), None)


def _str(where: str, t: Mapping[str, Any], key: str, default: str | None = None) -> str:
    value = t.get(key, default)
    if not isinstance(value, str) or not value or any(c.isspace() for c in value):
        raise ScenarioError(
            f"{where} {key}: must be a non-empty string without spaces, got {value!r}"
        )
    return value


def deploy(
    t: Mapping[str, Any],
    hosts: Any,
    robot_ids: tuple[str, ...],
    *,
    needs_localisation: bool,
    simulated: bool,
) -> DeploySpec:
    """``[deploy]`` and ``[[hosts]]``: which computer runs what (checked: one router, one
    coordinator, every robot's agent on exactly one host, ...). No hosts: a one-machine site."""
    where = "[deploy]"
    keys(where, t, {"router_port", "secure", "user", "install_dir", "tcp_rto_min_ms"})
    port = num(where, t, "router_port", default=7447, ge=1, le=65535)
    rto_min_ms = num(where, t, "tcp_rto_min_ms", default=20.0, ge=1.0, le=200.0)
    secure = t.get("secure", True)
    if not isinstance(secure, bool):
        raise ScenarioError(f"{where} secure: must be true or false, got {secure!r}")
    if hosts is None:
        hosts = []
    if not isinstance(hosts, list):
        raise ScenarioError(f"[[hosts]]: must be a list of tables, got {hosts!r}")
    out: list[HostSpec] = []
    for i, h in enumerate(hosts):
        hw = f"[[hosts]] #{i}"
        if not isinstance(h, dict):
            raise ScenarioError(f"{hw}: must be a table, got {h!r}")
        keys(hw, h, {"name", "address", "services", "robots"})
        name = _str(hw, h, "name")
        if not is_valid_id(name):
            raise ScenarioError(f"{hw} name: must match [A-Za-z0-9_-]{{1,32}}, got {name!r}")
        services = h.get("services", [])
        robots = h.get("robots", [])
        if not isinstance(services, list) or any(s not in SERVICES for s in services):
            raise ScenarioError(
                f"{hw} services: must be a list of {', '.join(SERVICES)}, got {services!r}"
            )
        if not isinstance(robots, list) or any(r not in robot_ids for r in robots):
            raise ScenarioError(
                f"{hw} robots: must list robots of [[robots]] ({', '.join(robot_ids)}), got {robots!r}"
            )
        out.append(HostSpec(name=name, address=_str(hw, h, "address"), services=tuple(services),
                            robots=tuple(robots)))  # fmt: skip
    spec = DeploySpec(
        router_port=int(port),
        secure=secure,
        user=_str(where, t, "user", "conga"),
        install_dir=_str(where, t, "install_dir", "/opt/robot-conga"),
        tcp_rto_min_ms=float(rto_min_ms),
        hosts=tuple(out),
    )
    if out:
        _check_hosts(spec, robot_ids, needs_localisation=needs_localisation, simulated=simulated)
    return spec


def _check_hosts(
    spec: DeploySpec, robot_ids: tuple[str, ...], *, needs_localisation: bool, simulated: bool
) -> None:
    names = [h.name for h in spec.hosts]
    if len(set(names)) != len(names):
        raise ScenarioError(f"[[hosts]]: duplicate host names {sorted(names)}")
    required = {"router": True, "coordinator": True, "teleop": True,
                "localisation": needs_localisation, "sim": simulated}  # fmt: skip
    for service in SERVICES:
        on = [h.name for h in spec.hosts if service in h.services]
        if len(on) > 1:
            raise ScenarioError(f"[[hosts]]: {service} runs on one host, listed on {on}")
        if required.get(service) and not on:
            raise ScenarioError(
                f"[[hosts]]: no host runs the {service}; add it to a host's services"
            )
    for rid in robot_ids:
        on = [h.name for h in spec.hosts if rid in h.robots]
        if len(on) != 1:
            raise ScenarioError(
                f"[[hosts]]: robot {rid}'s agent must run on exactly one host, found {on or 'none'}"
            )
