"""Every Zenoh key expression of Robot Conga, built in one place.

All keys live under ``conga/<fleet>/``. Fleet and robot ids match :data:`ID_PATTERN`, so each is
one key chunk with no wildcard or separator in it. No other module may contain a key literal: build
keys with these functions and parse them with :func:`robot_from_key`.

Wiring table (keys below ``conga/<fleet>/``; "tick" = once per lockstep simulation tick, whose rate
the scenario sets; message types from :mod:`conga.messages`):

===========================  ===========  =========================  =========  ===============
key                          publisher    subscribers                rate       message
===========================  ===========  =========================  =========  ===============
``clock/tick``               mocap_sim    all services               tick       Tick
``mocap/<robot>/pose``       mocap_sim    coordinator, robot_agent   tick       Pose
``truth/<robot>/pose``       mocap_sim    telemetry / report only    tick       Pose
``robot/<robot>/odom``       mocap_sim    robot_agent, telemetry     tick       Odometry
``robot/<robot>/reference``  coordinator  robot_agent <robot>        per pose   Reference
``robot/<robot>/cmd_vel``    robot_agent  mocap_sim (actuator)       per pose   VelocityCommand
``robot/<robot>/status``     robot_agent  coordinator, telemetry     ~10 Hz     AgentStatus
``robot/<robot>/state``      robot_agent  coordinator (restart)      queryable  (see below)
``teleop/cmd``               teleop       coordinator, robot_agent   on input   TeleopCommand
``path``                     coordinator  all (display, restart)     on replan  PathMessage
``roster``                   coordinator  all                        on change  Roster
``faults``                   injector     mocap_sim, the recording   on event   FaultEvent
``alive/agent/<robot>``      robot_agent  coordinator, mocap_sim     token      (none)
``alive/coordinator``        coordinator  mocap_sim, robot_agent     token      (none)
===========================  ===========  =========================  =========  ===============

The truth key carries simulated ground truth for the recording and the report; controllers must
never subscribe to it. ``alive/agent/<robot>`` is a liveliness token, not a publication: the
coordinator watches :func:`all_alive` to notice agents joining and leaving. ``robot/<robot>/state``
is a queryable, not a publication: each agent answers it with its AgentStatus, last Reference,
PathMessage and Roster (the contract is in ``services/robot_agent/state.py``).
"""

from __future__ import annotations

import re
from typing import TypeGuard

ID_PATTERN = r"[A-Za-z0-9_-]{1,32}"
"""Fleet and robot ids (also the shape of other id-like message strings)."""

DEFAULT_FLEET = "default"

_ID_RE = re.compile(ID_PATTERN)
_ROOT = "conga"
_ROBOT = "{robot}"

# Per-robot key templates below conga/<fleet>/; robot_from_key inverts exactly these.
_PER_ROBOT = {
    "pose": "mocap/{robot}/pose",
    "truth": "truth/{robot}/pose",
    "odom": "robot/{robot}/odom",
    "reference": "robot/{robot}/reference",
    "command": "robot/{robot}/cmd_vel",
    "agent_status": "robot/{robot}/status",
    "agent_alive": "alive/agent/{robot}",
    "agent_state": "robot/{robot}/state",
}


def is_valid_id(value: object) -> TypeGuard[str]:
    """Whether ``value`` is a str usable as a fleet or robot id."""
    return isinstance(value, str) and _ID_RE.fullmatch(value) is not None


def check_id(value: object, what: str = "robot id") -> str:
    """Return ``value`` if it is a valid id, else raise ValueError naming it."""
    if not is_valid_id(value):
        raise ValueError(f"invalid {what} {value!r}: must match {ID_PATTERN}")
    return value


def _fleet_key(fleet: str, rest: str) -> str:
    return f"{_ROOT}/{check_id(fleet, 'fleet id')}/{rest}"


def _robot_key(name: str, fleet: str, robot: str) -> str:
    return _fleet_key(fleet, _PER_ROBOT[name].replace(_ROBOT, check_id(robot)))


def _robot_wildcard(name: str, fleet: str) -> str:
    return _fleet_key(fleet, _PER_ROBOT[name].replace(_ROBOT, "*"))


def pose(fleet: str, robot: str) -> str:
    """Mocap / UWB pose measurement of one robot."""
    return _robot_key("pose", fleet, robot)


def truth(fleet: str, robot: str) -> str:
    """Simulated ground-truth pose of one robot (recording and report only)."""
    return _robot_key("truth", fleet, robot)


def odom(fleet: str, robot: str) -> str:
    """Wheel odometry of one robot."""
    return _robot_key("odom", fleet, robot)


def reference(fleet: str, robot: str) -> str:
    """Reference state the coordinator computed for one robot."""
    return _robot_key("reference", fleet, robot)


def command(fleet: str, robot: str) -> str:
    """Velocity command from one robot's agent to its actuator."""
    return _robot_key("command", fleet, robot)


def agent_status(fleet: str, robot: str) -> str:
    """Heartbeat / state of one robot's agent."""
    return _robot_key("agent_status", fleet, robot)


def agent_alive(fleet: str, robot: str) -> str:
    """Liveliness token key of one robot's agent."""
    return _robot_key("agent_alive", fleet, robot)


def agent_state(fleet: str, robot: str) -> str:
    """Queryable of one robot's agent: its state for a restarted coordinator."""
    return _robot_key("agent_state", fleet, robot)


def coordinator_alive(fleet: str) -> str:
    """Liveliness token key of the coordinator (mocap_sim waits for it before tick 0)."""
    return _fleet_key(fleet, "alive/coordinator")


def teleop(fleet: str) -> str:
    """Operator commands (turn, speed, stop, ...)."""
    return _fleet_key(fleet, "teleop/cmd")


def path(fleet: str) -> str:
    """The shared path, republished on every re-plan."""
    return _fleet_key(fleet, "path")


def roster(fleet: str) -> str:
    """Line order and robot states."""
    return _fleet_key(fleet, "roster")


def tick(fleet: str) -> str:
    """Lockstep simulation clock."""
    return _fleet_key(fleet, "clock/tick")


def faults(fleet: str) -> str:
    """Injected fault events."""
    return _fleet_key(fleet, "faults")


def all_poses(fleet: str) -> str:
    """Wildcard over :func:`pose` for every robot."""
    return _robot_wildcard("pose", fleet)


def all_truth(fleet: str) -> str:
    """Wildcard over :func:`truth` for every robot."""
    return _robot_wildcard("truth", fleet)


def all_odom(fleet: str) -> str:
    """Wildcard over :func:`odom` for every robot."""
    return _robot_wildcard("odom", fleet)


def all_references(fleet: str) -> str:
    """Wildcard over :func:`reference` for every robot."""
    return _robot_wildcard("reference", fleet)


def all_commands(fleet: str) -> str:
    """Wildcard over :func:`command` for every robot."""
    return _robot_wildcard("command", fleet)


def all_status(fleet: str) -> str:
    """Wildcard over :func:`agent_status` for every robot."""
    return _robot_wildcard("agent_status", fleet)


def all_alive(fleet: str) -> str:
    """Wildcard over :func:`agent_alive` for every robot (a liveliness subscription)."""
    return _robot_wildcard("agent_alive", fleet)


def all_agent_state(fleet: str) -> str:
    """Wildcard over :func:`agent_state` for every robot (a query selector)."""
    return _robot_wildcard("agent_state", fleet)


def everything(fleet: str) -> str:
    """Every key of one fleet (for a recorder)."""
    return _fleet_key(fleet, "**")


def robot_from_key(key: str) -> str:
    """The robot id inside a per-robot key (e.g. ``str(sample.key_expr)``).

    Raises ValueError if ``key`` is not a concrete per-robot key of a valid fleet.
    """
    chunks = str(key).split("/")
    if len(chunks) >= 2 and chunks[0] == _ROOT and is_valid_id(chunks[1]):
        rest = chunks[2:]
        for template in _PER_ROBOT.values():
            parts = template.split("/")
            if len(parts) == len(rest):
                robot = rest[parts.index(_ROBOT)]
                if is_valid_id(robot) and template.replace(_ROBOT, robot) == "/".join(rest):
                    return robot
    raise ValueError(f"not a per-robot key: {key!r}")
