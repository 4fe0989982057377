"""Every Zenoh key expression of Robot Conga, built in one place.

All keys live under ``conga/<fleet>/``. Fleet and robot ids match :data:`ID_PATTERN`, so each is
one key chunk with no wildcard or separator in it. No other module may contain a key literal: build
keys with these functions and parse them with :func:`robot_from_key`.

Wiring table (keys below ``conga/<fleet>/``; "frame" = once per localisation frame, at the
localisation system's rate, e.g. 120 Hz for optical motion capture; N robots; message types from
:mod:`conga.messages`):

==========================  ================  =========================  ===========  =================
key                         publisher         subscribers                rate         message
==========================  ================  =========================  ===========  =================
``loc/frames``              localisation      coordinator, robot_agent   frame        Frame
                            (mocap_sim or
                            the bridge)
``line/references``         coordinator       robot_agent (all)          frame        References
``robot/<robot>/cmd_vel``   robot_agent       mocap_sim (sim driver)     frame        VelocityCommand
``robot/<robot>/odom``      simulated base    robot_agent <robot>,       frame        Odometry
                            (mocap_sim)       coordinator (UWB filter)
``robot/<robot>/status``    robot_agent       coordinator, tools         5 Hz         AgentStatus
``robot/<robot>/state``     robot_agent       coordinator (restart)      queryable    (see below)
``line/status``             coordinator       teleop, launcher, tools    10 Hz        CoordinatorStatus
``line/path``               coordinator       robot_agent (restart)      on change,   PathMessage
                                                                         1 Hz
``line/roster``             coordinator       robot_agent (restart)      on change,   Roster
                                                                         1 Hz
``teleop/cmd``              teleop            coordinator, robot_agent   on input     TeleopCommand
``faults``                  fault injector    mocap_sim, the recording   on event     FaultEvent
``alive/agent/<robot>``     robot_agent       coordinator, mocap_sim     token        (none)
``alive/coordinator``       coordinator       mocap_sim, robot_agent     token        (none)
==========================  ================  =========================  ===========  =================

Per frame the bus carries at most 2N + 2 publications: the frame, the references, N commands and
(simulated bases only) N odometry messages; status, path and roster come at their own low rates.
A real robot's commands and odometry travel on its ROS 2 topics instead (issue [2/4]); ground
truth never travels: mocap_sim records it in its own recording. ``alive/...`` keys are liveliness
tokens, not publications; ``robot/<robot>/state`` is a queryable answered with the agent's
AgentStatus, last References, PathMessage and Roster (the contract: :mod:`conga.agent_state`).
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
    "odom": "robot/{robot}/odom",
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


def odom(fleet: str, robot: str) -> str:
    """Wheel odometry of one robot."""
    return _robot_key("odom", fleet, robot)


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
    """Liveliness token key of the coordinator (mocap_sim waits for it before frame 0)."""
    return _fleet_key(fleet, "alive/coordinator")


def teleop(fleet: str) -> str:
    """Operator commands (turn, speed, stop, ...)."""
    return _fleet_key(fleet, "teleop/cmd")


def path(fleet: str) -> str:
    """The shared path, republished on every re-plan and once a second."""
    return _fleet_key(fleet, "line/path")


def roster(fleet: str) -> str:
    """Line order and robot states."""
    return _fleet_key(fleet, "line/roster")


def frames(fleet: str) -> str:
    """Localisation frames: the fleet's clock."""
    return _fleet_key(fleet, "loc/frames")


def references(fleet: str) -> str:
    """Every robot's reference, one message per frame."""
    return _fleet_key(fleet, "line/references")


def coordinator_status(fleet: str) -> str:
    """The coordinator's state and clock, for operators and tools."""
    return _fleet_key(fleet, "line/status")


def line(fleet: str) -> str:
    """Wildcard over everything the coordinator publishes (references, status, path, roster)."""
    return _fleet_key(fleet, "line/**")


def faults(fleet: str) -> str:
    """Injected fault events."""
    return _fleet_key(fleet, "faults")


def all_odom(fleet: str) -> str:
    """Wildcard over :func:`odom` for every robot."""
    return _robot_wildcard("odom", fleet)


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
    """Every key of one fleet (for a recorder or an observer)."""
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


_FLEET_KINDS = {
    "loc/frames": "frames",
    "line/references": "references",
    "line/status": "coordinator_status",
    "line/path": "path",
    "line/roster": "roster",
    "teleop/cmd": "teleop",
    "faults": "faults",
    "alive/coordinator": "coordinator_alive",
}
PER_FRAME_KINDS = frozenset({"frames", "references", "command", "odom"})
"""The publications the bus carries once per frame (at most 2N + 2 of them per frame)."""


def kind_of(key: str) -> str | None:
    """What a concrete key of this project is (``"frames"``, ``"command"``, ``"odom"``, ...: the
    builder's name), or None for a key that is not one of ours."""
    chunks = str(key).split("/")
    if len(chunks) < 3 or chunks[0] != _ROOT or not is_valid_id(chunks[1]):
        return None
    rest = "/".join(chunks[2:])
    if rest in _FLEET_KINDS:
        return _FLEET_KINDS[rest]
    try:
        robot_from_key(key)
    except ValueError:
        return None
    for name, template in _PER_ROBOT.items():
        parts = template.split("/")
        if len(parts) == len(chunks) - 2 and all(
            p in (c, _ROBOT) for p, c in zip(parts, chunks[2:], strict=True)
        ):
            return name
    return None
