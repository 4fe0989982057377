"""Who may say and hear what on a site's fleet router: roles, their grants, and Zenoh's
``access_control`` generated from them (default deny; subjects by certificate common name).

A *role* is an identity with its own key and certificate (``conga certs``): its common name is the
role. Every role but the router is a Zenoh client of the router, so every message crosses the
router's access control. A role's :class:`Grant` lists, as key expressions built by
:mod:`conga.keys`, what it publishes, subscribes to, declares as liveliness tokens, watches
(liveliness subscriptions), answers (queryables) and asks (queries). The wiring is the table in
:mod:`conga.keys`:

* ``coordinator``: puts ``line/**`` (references, path, roster, status) and the token
  ``alive/coordinator``; hears frames, every simulated base's odometry and teleop; watches
  ``alive/agent/*``; asks ``robot/*/state`` (a restart's take-over).
* ``agent-<id>``: puts ``robot/<id>/cmd_vel`` (a simulated base only: a ROS 2 base hears its commands
  on its own router) and ``robot/<id>/status``, the token ``alive/agent/<id>``, answers
  ``robot/<id>/state``; hears frames, references, path, roster, teleop, its base's odometry;
  watches ``alive/coordinator``.
* ``teleop``: puts ``teleop/cmd``; hears ``line/status``.
* ``localisation`` (a real site) or ``sim`` (the simulator): puts ``loc/frames``; the simulator also
  every simulated base's odometry, hears ``robot/*/cmd_vel`` and ``faults``, watches every token.
* ``observer`` (tools: recorders, the census, tests): hears everything, says nothing.

How Zenoh 1.10 checks, and therefore the rules (measured, see the README's security section):
a put needs ``put`` ingress for the publisher and ``put`` egress plus ``declare_subscriber``
ingress for the subscriber; a declaration or a query is checked as the key expression declared,
wildcards included (the coordinator's ``robot/*/odom`` needs a rule that includes
``robot/*/odom``, an agent's queryable needs ``query`` egress on ``robot/*/state`` to be asked by
the coordinator's wildcard get); a declared publisher only sends once it has seen a matching
subscriber's declaration, so every role may see the others' declarations (``declare_subscriber`` and
``declare_queryable`` egress on the fleet's keys: metadata, never data).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from conga import keys
from conga.scenario import Scenario

ROUTER = "router"
COORDINATOR = "coordinator"
TELEOP = "teleop"
LOCALISATION = "localisation"
SIM = "sim"
OBSERVER = "observer"
AGENT_PREFIX = "agent-"


def agent_role(robot_id: str) -> str:
    """The role (certificate common name) of one robot's agent."""
    return AGENT_PREFIX + keys.check_id(robot_id)


def robot_of_role(role: str) -> str | None:
    """The robot of an agent role, None for any other role."""
    if role.startswith(AGENT_PREFIX) and keys.is_valid_id(role[len(AGENT_PREFIX) :]):
        return role[len(AGENT_PREFIX) :]
    return None


@dataclass(frozen=True, kw_only=True)
class Grant:
    """What one role may do on the bus (key expressions, wildcards allowed)."""

    role: str
    puts: tuple[str, ...] = ()
    hears: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    watches: tuple[str, ...] = ()
    answers: tuple[str, ...] = ()
    """Queryables it declares (and replies on)."""
    asked_as: tuple[str, ...] = ()
    """The selectors others query its queryables with (a wildcard get reaches it only so)."""
    asks: tuple[str, ...] = ()
    sees_declarations: tuple[str, ...] = field(default=())
    """Where it may learn of others' subscribers and queryables (its declared publishers need it)."""


def client_roles(scenario: Scenario) -> tuple[str, ...]:
    """Every role of a site that is a client of the router, in a stable order."""
    roles = [COORDINATOR, TELEOP]
    if scenario.localisation.source != "sim":
        roles.append(LOCALISATION)
    if scenario.simulated:
        roles.append(SIM)
    roles.append(OBSERVER)
    roles += [agent_role(rid) for rid in scenario.robot_ids]
    return tuple(roles)


def site_roles(scenario: Scenario) -> tuple[str, ...]:
    """Every role that gets a certificate: the router and every client role."""
    return (ROUTER, *client_roles(scenario))


def grants(scenario: Scenario, fleet: str = keys.DEFAULT_FLEET) -> dict[str, Grant]:
    """Every client role's grant for this site (the router's own session is not filtered)."""
    f = fleet
    everything = (keys.everything(f),)
    simulated_bases = [r.robot_id for r in scenario.robots if r.driver == "sim"]
    frames_from = LOCALISATION if scenario.localisation.source != "sim" else SIM
    out = {
        COORDINATOR: Grant(
            role=COORDINATOR,
            puts=(keys.line(f),),
            hears=(keys.frames(f), keys.all_odom(f), keys.teleop(f)),
            tokens=(keys.coordinator_alive(f),),
            watches=(keys.all_alive(f),),
            asks=(keys.all_agent_state(f),),
            sees_declarations=everything,
        ),
        TELEOP: Grant(
            role=TELEOP,
            puts=(keys.teleop(f),),
            hears=(keys.coordinator_status(f),),
            sees_declarations=everything,
        ),
        OBSERVER: Grant(
            role=OBSERVER,
            hears=everything,
            watches=(keys.everything(f),),
        ),
    }
    frame_puts = (keys.frames(f),)
    if frames_from == LOCALISATION:
        out[LOCALISATION] = Grant(role=LOCALISATION, puts=frame_puts, sees_declarations=everything)
    if scenario.simulated:
        out[SIM] = Grant(
            role=SIM,
            puts=(
                *(frame_puts if frames_from == SIM else ()),
                *(keys.odom(f, rid) for rid in simulated_bases),
            ),
            hears=(keys.all_commands(f), keys.faults(f)),
            watches=(keys.all_alive(f), keys.coordinator_alive(f)),
            sees_declarations=everything,
        )
    for r in scenario.robots:
        rid, simulated = r.robot_id, r.driver == "sim"
        role = agent_role(rid)
        out[role] = Grant(
            role=role,
            puts=(*((keys.command(f, rid),) if simulated else ()), keys.agent_status(f, rid)),
            hears=(
                keys.frames(f),
                keys.references(f),
                keys.path(f),
                keys.roster(f),
                keys.teleop(f),
                *((keys.odom(f, rid),) if simulated else ()),
            ),
            tokens=(keys.agent_alive(f, rid),),
            watches=(keys.coordinator_alive(f),),
            answers=(keys.agent_state(f, rid),),
            asked_as=(keys.all_agent_state(f),),
            sees_declarations=everything,
        )
    return out


def _rule(rule_id: str, messages: Iterable[str], flow: str, key_exprs: Iterable[str]) -> Any:
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": [flow],
        "permission": "allow",
        "key_exprs": list(dict.fromkeys(key_exprs)),
    }


def rules_of(grant: Grant) -> list[dict[str, Any]]:
    """Zenoh ACL rules (allow) for one grant: one per (what, direction), none with no keys."""
    g, r = grant, grant.role
    wanted = [
        (f"{r}.put", ["put"], "ingress", g.puts),
        (f"{r}.hear", ["declare_subscriber"], "ingress", g.hears),
        (f"{r}.hear.data", ["put"], "egress", g.hears),
        (f"{r}.token", ["liveliness_token"], "ingress", g.tokens),
        (f"{r}.watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", g.watches),
        (f"{r}.watch.data", ["liveliness_token"], "egress", g.watches),
        (f"{r}.answer", ["declare_queryable", "reply"], "ingress", g.answers),
        (f"{r}.answer.asked", ["query"], "egress", (*g.answers, *g.asked_as)),
        (f"{r}.ask", ["query"], "ingress", g.asks),
        (f"{r}.ask.replies", ["reply"], "egress", g.asks),
        (
            f"{r}.see",
            ["declare_subscriber", "declare_queryable"],
            "egress",
            g.sees_declarations,
        ),
    ]
    return [_rule(i, m, flow, k) for i, m, flow, k in wanted if k]


def access_control(grant_by_role: dict[str, Grant]) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, one subject per role (matched by
    the certificate's common name), one policy per role naming its rules."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role, grant in grant_by_role.items():
        own = rules_of(grant)
        if not own:
            continue
        rules += own
        subjects.append({"id": role, "cert_common_names": [role]})
        policies.append({"id": role, "rules": [x["id"] for x in own], "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def site_access_control(scenario: Scenario, fleet: str = keys.DEFAULT_FLEET) -> dict[str, Any]:
    """The generated access control of a site (what ``conga deploy`` writes into router.json5)."""
    return access_control(grants(scenario, fleet))
