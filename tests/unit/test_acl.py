"""The router's access control, generated from a site: who may put, hear, declare and ask what
(checked with Zenoh's own key-expression inclusion, as the router checks it)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import zenoh

from conga import acl, keys
from conga.scenario import Scenario, load, parse

EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "sites" / "example.toml"
F = keys.DEFAULT_FLEET


def sim_site(robots: tuple[str, ...] = ("tb1", "tb2", "tb3")) -> Scenario:
    hosts: list[dict[str, Any]] = [
        {"name": "base", "address": "10.0.0.1", "services": ["router", "coordinator", "teleop"]},
        {"name": "sim", "address": "10.0.0.2", "services": ["sim"]},
    ]
    hosts += [
        {"name": f"{r}-pc", "address": f"10.0.0.{10 + i}", "robots": [r]}
        for i, r in enumerate(robots)
    ]
    return parse(
        {
            "fleet": {"spacing_m": 1.0, "speed_mps": 0.18},
            "robots": [{"id": r} for r in robots],
            "deploy": {},
            "hosts": hosts,
        }
    )


def allowed(cfg: dict[str, Any], role: str, message: str, flow: str, key: str) -> bool:
    """Whether the router lets ``role`` do ``message`` (``flow``) on ``key`` (a declared or put
    key expression): some rule of its policy allows it and includes the key expression."""
    policy = next((p for p in cfg["policies"] if role in p["subjects"]), None)
    if policy is None:
        return cfg["default_permission"] == "allow"
    rules = {r["id"]: r for r in cfg["rules"]}
    for rid in policy["rules"]:
        r = rules[rid]
        applies = message in r["messages"] and flow in r["flows"] and r["permission"] == "allow"
        if applies and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"]):
            return True
    return False


def putters(cfg: dict[str, Any], roles: tuple[str, ...], key: str) -> set[str]:
    return {r for r in roles if allowed(cfg, r, "put", "ingress", key)}


@pytest.fixture(scope="module")
def site() -> tuple[Scenario, dict[str, Any], tuple[str, ...]]:
    s = sim_site()
    return s, acl.site_access_control(s), acl.client_roles(s)


def test_default_deny_one_subject_per_role_by_common_name(site: Any) -> None:
    s, cfg, roles = site
    assert cfg["enabled"] is True and cfg["default_permission"] == "deny"
    assert {x["id"] for x in cfg["subjects"]} == set(roles)
    for subject in cfg["subjects"]:
        assert subject["cert_common_names"] == [subject["id"]]  # the CN is the role
        assert set(subject) == {"id", "cert_common_names"}  # no zid / interface: not authenticated
    ids = [r["id"] for r in cfg["rules"]]
    assert len(ids) == len(set(ids))
    assert all(
        r["key_exprs"] and r["messages"] and r["permission"] == "allow" for r in cfg["rules"]
    )
    assert acl.ROUTER not in roles and acl.site_roles(s)[0] == acl.ROUTER


def test_only_the_owner_may_put_each_key(site: Any) -> None:
    s, cfg, roles = site
    owners = {
        keys.references(F): {"coordinator"},
        keys.path(F): {"coordinator"},
        keys.roster(F): {"coordinator"},
        keys.coordinator_status(F): {"coordinator"},
        keys.teleop(F): {"teleop"},
        keys.frames(F): {"sim"},
        keys.faults(F): set(),
        keys.everything(F): set(),
    }
    for rid in s.robot_ids:
        owners[keys.command(F, rid)] = {f"agent-{rid}"}
        owners[keys.agent_status(F, rid)] = {f"agent-{rid}"}
        owners[keys.odom(F, rid)] = {"sim"}
        owners[keys.agent_state(F, rid)] = set()  # answered, never put
    for key, who in owners.items():
        assert putters(cfg, roles, key) == who, key
    # nobody may put with a wildcard that covers keys of others
    assert putters(cfg, roles, keys.all_commands(F)) == set()


def test_tokens_queryables_and_queries_belong_to_their_roles(site: Any) -> None:
    s, cfg, roles = site

    def who(message: str, flow: str, key: str) -> set[str]:
        return {r for r in roles if allowed(cfg, r, message, flow, key)}

    assert who("liveliness_token", "ingress", keys.coordinator_alive(F)) == {"coordinator"}
    assert who("query", "ingress", keys.all_agent_state(F)) == {"coordinator"}
    assert who("reply", "egress", keys.agent_state(F, "tb1")) == {"coordinator"}
    for rid in s.robot_ids:
        assert who("liveliness_token", "ingress", keys.agent_alive(F, rid)) == {f"agent-{rid}"}
        assert who("declare_queryable", "ingress", keys.agent_state(F, rid)) == {f"agent-{rid}"}
        assert who("reply", "ingress", keys.agent_state(F, rid)) == {f"agent-{rid}"}
        # the coordinator's wildcard get is forwarded to every agent's queryable
        assert allowed(cfg, f"agent-{rid}", "query", "egress", keys.all_agent_state(F))
    assert who("liveliness_token", "ingress", keys.all_alive(F)) == set()


# What each service declares (services/*: its subscriptions, liveliness subscriptions).
HEARS = {
    "coordinator": [keys.frames(F), keys.all_odom(F), keys.teleop(F)],
    "teleop": [keys.coordinator_status(F)],
    "sim": [keys.all_commands(F), keys.faults(F)],
    "observer": [keys.everything(F)],
    "agent-tb1": [keys.frames(F), keys.references(F), keys.teleop(F), keys.path(F),
                  keys.roster(F), keys.odom(F, "tb1")],
}  # fmt: skip
WATCHES = {
    "coordinator": [keys.all_alive(F)],
    "sim": [keys.all_alive(F), keys.coordinator_alive(F)],
    "agent-tb1": [keys.coordinator_alive(F)],
}


def test_every_service_may_declare_what_it_needs(site: Any) -> None:
    _, cfg, _ = site
    for role, subs in HEARS.items():
        for k in subs:  # declared as written, wildcards included
            assert allowed(cfg, role, "declare_subscriber", "ingress", k), (role, k)
    for role, subs in WATCHES.items():
        for k in subs:
            assert allowed(cfg, role, "declare_liveliness_subscriber", "ingress", k), (role, k)
            assert allowed(cfg, role, "liveliness_token", "egress", k.replace("*", "tb1"))
    # and receives the samples of those keys
    assert allowed(cfg, "coordinator", "put", "egress", keys.odom(F, "tb3"))
    assert allowed(cfg, "sim", "put", "egress", keys.command(F, "tb2"))
    assert allowed(cfg, "agent-tb1", "put", "egress", keys.references(F))


def test_nobody_hears_more_than_it_needs(site: Any) -> None:
    _, cfg, _ = site
    agent = "agent-tb1"
    for k in (
        keys.command(F, "tb2"),
        keys.odom(F, "tb2"),
        keys.all_commands(F),
        keys.everything(F),
        keys.agent_status(F, "tb2"),
        keys.coordinator_status(F),
    ):
        assert not allowed(cfg, agent, "declare_subscriber", "ingress", k), k  # fmt: skip
        assert not allowed(cfg, agent, "put", "egress", k.replace("*", "tb2")), k
    assert not allowed(cfg, agent, "declare_liveliness_subscriber", "ingress", keys.all_alive(F))
    assert not allowed(cfg, agent, "query", "ingress", keys.agent_state(F, "tb2"))
    assert not allowed(cfg, "teleop", "declare_subscriber", "ingress", keys.references(F))
    # the observer hears everything and may say nothing at all
    says = ("put", "delete", "liveliness_token", "declare_queryable", "query")
    assert not any(allowed(cfg, "observer", m, "ingress", keys.everything(F)) for m in says)
    assert not any(
        allowed(cfg, "observer", "put", "ingress", k) for k in (keys.frames(F), keys.teleop(F))
    )
    # a stranger (a certificate of the CA with another CN) gets the default: deny
    assert not allowed(cfg, "stranger", "declare_subscriber", "ingress", keys.frames(F))


def test_declared_publishers_see_the_wildcard_subscribers_they_serve(site: Any) -> None:
    _, cfg, _ = site
    # the simulator's robot/*/cmd_vel and the observer's ** reach an agent's declared publisher
    for k in (keys.all_commands(F), keys.everything(F)):
        assert allowed(cfg, "agent-tb1", "declare_subscriber", "egress", k)
    assert allowed(cfg, "coordinator", "declare_subscriber", "egress", keys.everything(F))


def test_ros2_robots_command_their_base_off_the_fleet_router() -> None:
    s = load(EXAMPLE)
    g = acl.grants(s)
    assert set(g) == {"coordinator", "teleop", "localisation", "observer",
                      "agent-tb1", "agent-tb2", "agent-tb3", "agent-tb4"}  # fmt: skip
    assert g["agent-tb1"].puts == (keys.agent_status(F, "tb1"),)  # no cmd_vel on the fleet bus
    assert keys.odom(F, "tb1") not in g["agent-tb1"].hears
    assert g["localisation"].puts == (keys.frames(F),)
    assert putters(acl.access_control(g), tuple(g), keys.frames(F)) == {"localisation"}


def test_roles_and_fleet_ids_are_checked() -> None:
    assert acl.agent_role("tb1") == "agent-tb1"
    assert acl.robot_of_role("agent-tb1") == "tb1"
    assert acl.robot_of_role("coordinator") is None
    assert acl.robot_of_role("agent-") is None
    with pytest.raises(ValueError, match="robot id"):
        acl.agent_role("tb/1")
    cfg = acl.site_access_control(sim_site(), "lab")
    assert all(k.startswith("conga/lab/") for r in cfg["rules"] for k in r["key_exprs"])
