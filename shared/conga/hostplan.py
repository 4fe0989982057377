"""Which computer of a site runs what, with which command: the plan ``conga deploy`` writes out.

From a site file's ``[deploy]`` and ``[[hosts]]`` (:class:`conga.site.DeploySpec`): every role of
:mod:`conga.acl` is placed on one host (the router, coordinator, teleop, localisation and
simulator where their host lists them; each agent on its robot's host; the observer, the tools'
identity, on the viewer's host or else the router's), and each role that is a process gets its
command line and a systemd unit (``conga-<role>.service``; agents share the template
``conga-agent@.service``, ``%i`` the robot id). Every path is absolute: the deployment's files
(``OUT``), the certificates (``CERTS``) and the code (``install_dir``) live at the same paths on
every host.
"""

from __future__ import annotations

from dataclasses import dataclass

from conga import acl
from conga.keys import DEFAULT_FLEET
from conga.scenario import Scenario, ScenarioError
from conga.site import HostSpec

MODULES = {
    acl.COORDINATOR: "services.coordinator",
    acl.TELEOP: "services.teleop",
    acl.LOCALISATION: "services.localisation",
    acl.SIM: "services.mocap_sim",
}
"""The service package each non-agent role runs (agents run ``services.robot_agent``)."""
AGENT_UNIT = "conga-agent@.service"
RUN_DIR = "/var/lib/robot-conga"
"""Where deployed services write their logs and recordings (systemd's StateDirectory)."""


@dataclass(frozen=True, kw_only=True)
class Paths:
    """Absolute directories: the deployment's files, the certificates, the code."""

    out: str
    certs: str
    install_dir: str

    def __post_init__(self) -> None:
        for name in ("out", "certs", "install_dir"):
            value = getattr(self, name)
            if not value.startswith("/"):
                raise ValueError(f"{name}: must be an absolute path, got {value!r}")

    @property
    def python(self) -> str:
        return f"{self.install_dir}/.venv/bin/python"

    @property
    def scenario(self) -> str:
        return f"{self.out}/scenario.toml"

    @property
    def ca(self) -> str:
        return f"{self.certs}/ca.pem"

    def config(self, role: str) -> str:
        return f"{self.out}/{role}.json5"

    def cert(self, role: str) -> str:
        return f"{self.certs}/{role}.pem"

    def key(self, role: str) -> str:
        return f"{self.certs}/{role}.key"


@dataclass(frozen=True, kw_only=True)
class HostPlan:
    name: str
    address: str
    roles: tuple[str, ...]
    units: tuple[str, ...]
    """The systemd units to enable on this host (agent instances: ``conga-agent@tb1.service``)."""


def check_deployable(scenario: Scenario) -> None:
    """Fail fast on a site that cannot be spread over hosts as it is."""
    spec = scenario.deploy
    if not spec.hosts:
        raise ScenarioError(
            "[[hosts]]: the site lists no hosts; add [deploy] and one [[hosts]] table per "
            "computer (see deploy/sites/example.toml)"
        )
    if scenario.sim.stand_in:
        raise ScenarioError(
            "[sim] stand_in: the simulator standing in for ROS 2 robots plays their routers on "
            '127.0.0.1, one machine only; deploy real robots, or simulated ones (driver = "sim")'
        )
    if not spec.secure:
        return
    for r in scenario.robots:
        if r.driver == "ros2" and not (r.endpoint or scenario.ros2.endpoint):
            raise ScenarioError(
                f"[[robots]] {r.robot_id}: a ROS 2 robot of a secured site needs endpoint = "
                '"tcp/127.0.0.1:7447" (its own rmw_zenohd): the fleet router carries only the '
                "fleet's keys, and its access control refuses ROS 2 topics"
            )
    loc = scenario.localisation
    if loc.source == "ros2" and not (loc.endpoint or scenario.ros2.endpoint):
        raise ScenarioError(
            "[localisation] endpoint: a ros2 localisation of a secured site needs the Zenoh "
            "router its poses are on (the fleet router refuses ROS 2 topics)"
        )


def role_hosts(scenario: Scenario) -> dict[str, HostSpec]:
    """Every role of :func:`conga.acl.site_roles` and the host it runs on."""
    check_deployable(scenario)
    spec = scenario.deploy
    out: dict[str, HostSpec] = {}
    for role in acl.site_roles(scenario):
        rid = acl.robot_of_role(role)
        if rid is not None:
            host = spec.host_of_robot(rid)
        elif role == acl.OBSERVER:
            host = spec.host_of("viewer") or spec.host_of("router")
        else:
            host = spec.host_of(role)
        if host is None:  # the site file's checks make every needed service run somewhere
            raise ScenarioError(f"[[hosts]]: no host runs the {role}")
        out[role] = host
    return out


def router_address(scenario: Scenario) -> str:
    return role_hosts(scenario)[acl.ROUTER].address


def unit_of(role: str) -> str | None:
    """The systemd unit (instance) a role runs as; None for the observer (a tools' identity)."""
    rid = acl.robot_of_role(role)
    if rid is not None:
        return f"conga-agent@{rid}.service"
    if role == acl.OBSERVER:
        return None
    return f"conga-{role}.service"


def host_plans(scenario: Scenario) -> tuple[HostPlan, ...]:
    """Per host of the site, in the site file's order: its roles and the units to enable."""
    hosts = role_hosts(scenario)
    plans = []
    for h in scenario.deploy.hosts:
        roles = tuple(role for role, host in hosts.items() if host.name == h.name)
        units = tuple(u for u in (unit_of(r) for r in roles) if u is not None)
        plans.append(HostPlan(name=h.name, address=h.address, roles=roles, units=units))
    return tuple(plans)


def _service_argv(
    module: str, paths: Paths, *, config: str, fleet: str, run_id: str, run_dir: str
) -> list[str]:
    return [
        paths.python, "-m", module, paths.scenario,
        "--zenoh-config", config,
        "--fleet", fleet,
        "--run-id", run_id,
        "--run-dir", run_dir,
        "--clock", "realtime",
    ]  # fmt: skip


def command(
    role: str,
    paths: Paths,
    *,
    run_id: str,
    fleet: str = DEFAULT_FLEET,
    run_dir: str = RUN_DIR,
) -> list[str]:
    """The argv of a role's process (what its systemd unit runs). A deployed site runs on wall
    time (``--clock realtime``): its clock is the localisation's, the network's delays are real."""
    if role == acl.ROUTER:
        return [paths.python, "-m", "services.cli", "router", "--config", paths.config(role)]
    rid = acl.robot_of_role(role)
    if rid is not None:
        return _agent_argv(rid, paths, fleet=fleet, run_id=run_id, run_dir=run_dir)
    if role not in MODULES:
        raise ValueError(f"role {role!r} runs no process; known: {', '.join(MODULES)}")
    return _service_argv(
        MODULES[role], paths, config=paths.config(role), fleet=fleet, run_id=run_id,
        run_dir=run_dir,
    )  # fmt: skip


def _agent_argv(robot: str, paths: Paths, *, fleet: str, run_id: str, run_dir: str) -> list[str]:
    config = paths.config(f"{acl.AGENT_PREFIX}{robot}")
    argv = _service_argv(
        "services.robot_agent", paths, config=config, fleet=fleet, run_id=run_id, run_dir=run_dir
    )
    return [*argv, "--robot", robot]


def _unit(description: str, argv: list[str], *, user: str, install_dir: str) -> str:
    return (
        "[Unit]\n"
        f"Description={description}\n"
        "Wants=network-online.target\n"
        "After=network-online.target\n"
        "\n"
        "[Service]\n"
        "Type=simple\n"
        f"User={user}\n"
        f"WorkingDirectory={install_dir}\n"
        "StateDirectory=robot-conga\n"
        "Environment=PYTHONUNBUFFERED=1 RERUN_ANALYTICS=0\n"
        f"ExecStart={' '.join(argv)}\n"
        "Restart=on-failure\n"
        "RestartSec=2\n"
        "TimeoutStopSec=20\n"
        "\n"
        "[Install]\n"
        "WantedBy=multi-user.target\n"
    )


def unit_files(scenario: Scenario, paths: Paths, *, fleet: str = DEFAULT_FLEET) -> dict[str, str]:
    """File name -> text of every systemd unit the site needs (one agent template)."""
    spec, name = scenario.deploy, scenario.name
    kw = {"user": spec.user, "install_dir": spec.install_dir}
    out: dict[str, str] = {}
    for role in acl.site_roles(scenario):
        unit = unit_of(role)
        if unit is None or acl.robot_of_role(role) is not None:
            continue
        argv = command(role, paths, run_id=name, fleet=fleet)
        out[unit] = _unit(f"Robot Conga {role} (site {name})", argv, **kw)
    if scenario.robots:
        argv = _agent_argv("%i", paths, fleet=fleet, run_id=name, run_dir=RUN_DIR)
        out[AGENT_UNIT] = _unit(f"Robot Conga agent of robot %i (site {name})", argv, **kw)
    return out


SYSCTL_FILE = "99-robot-conga.conf"
"""The host tuning every host of a site installs into ``/etc/sysctl.d/``."""


def sysctl_text(scenario: Scenario) -> str:
    """The sysctl.d file every host of the site installs (``sysctl --system`` applies it).

    One setting: the floor of TCP's retransmission timeout (``[deploy] tcp_rto_min_ms``). Every
    link of a site is TCP (TLS over TCP when secure), and a lost segment holds back everything
    sent after it until it is sent again; Linux waits at least 200 ms for that. Through 5 % loss
    each way (a bad Wi-Fi cell) a 360-message/s stream stalled past 100 ms 36 times in 30 s and
    past 250 ms (an agent's watchdog) 5 times, longest 648 ms; at a 20 ms floor, never past 100
    ms (``tests/integration/tcp_stall.py``). Each watchdog stop cost a robot centimetres. Above the floor the timeout still follows the round trip Linux measures, so a
    slow link is not flooded with early retransmissions. ``net.ipv4.tcp_rto_min_us`` needs
    Linux 6.11 or later; on older kernels the same floor is a route attribute (``ip route
    change <the site's subnet> dev <its interface> rto_min <N>ms``), as the README says.
    """
    spec = scenario.deploy
    us = round(spec.tcp_rto_min_ms * 1000.0)
    return (
        f"# Robot Conga site {scenario.name!r}: TCP on the site's links, on every host.\n"
        "# Generated by `conga deploy` from the site file ([deploy] tcp_rto_min_ms): do not edit.\n"
        f"# Install as /etc/sysctl.d/{SYSCTL_FILE}, then `sudo sysctl --system`.\n"
        f"# A lost segment is sent again after {spec.tcp_rto_min_ms:g} ms at the earliest, not "
        "Linux's 200 ms\n"
        "# (the timeout still follows the measured round trip above that floor).\n"
        f"net.ipv4.tcp_rto_min_us = {us}\n"
    )
