"""Key expressions: shapes, wildcard coverage (by Zenoh's own matcher), parsing, id checks."""

from __future__ import annotations

import itertools

import pytest
import zenoh
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from conga import keys

ids = st.from_regex(keys.ID_PATTERN, fullmatch=True)
NO_DEADLINE = settings(deadline=None)  # a shared 2-core machine: never fail on timing

PER_ROBOT = {
    keys.pose: keys.all_poses,
    keys.truth: keys.all_truth,
    keys.odom: keys.all_odom,
    keys.reference: keys.all_references,
    keys.command: keys.all_commands,
    keys.agent_status: keys.all_status,
    keys.agent_alive: keys.all_alive,
}
PER_FLEET = [keys.teleop, keys.path, keys.roster, keys.tick, keys.faults]
BAD_IDS = ["", "a" * 33, "a/b", "r*", "r$x", "**", "a b", "r?", "r#", "é", "r\n", "r0/", 7, None]


def test_documented_shapes() -> None:
    assert keys.pose("default", "r0") == "conga/default/mocap/r0/pose"
    assert keys.truth("f", "r0") == "conga/f/truth/r0/pose"
    assert keys.odom("f", "r0") == "conga/f/robot/r0/odom"
    assert keys.reference("f", "r0") == "conga/f/robot/r0/reference"
    assert keys.command("f", "r0") == "conga/f/robot/r0/cmd_vel"
    assert keys.agent_status("f", "r0") == "conga/f/robot/r0/status"
    assert keys.agent_alive("f", "r0") == "conga/f/alive/agent/r0"
    assert keys.all_poses("f") == "conga/f/mocap/*/pose"
    assert keys.all_alive("f") == "conga/f/alive/agent/*"
    assert keys.DEFAULT_FLEET == "default"


@NO_DEADLINE
@given(fleet=ids, robot=ids)
def test_each_key_is_canonical_and_matched_only_by_its_own_wildcard(fleet: str, robot: str) -> None:
    for make, wildcard in PER_ROBOT.items():
        key = make(fleet, robot)
        assert str(zenoh.KeyExpr(key)) == key  # canonical, valid, no wildcard inside
        assert zenoh.KeyExpr(wildcard(fleet)).includes(zenoh.KeyExpr(key))
        assert zenoh.KeyExpr(keys.everything(fleet)).includes(zenoh.KeyExpr(key))
        for other in PER_ROBOT.values():
            if other is not wildcard:
                assert not zenoh.KeyExpr(other(fleet)).intersects(zenoh.KeyExpr(key))


@NO_DEADLINE
@given(fleet=ids, other=ids, robot=ids)
def test_wildcards_do_not_cross_fleets(fleet: str, other: str, robot: str) -> None:
    assume(fleet != other)
    for make, wildcard in PER_ROBOT.items():
        assert not zenoh.KeyExpr(wildcard(other)).intersects(zenoh.KeyExpr(make(fleet, robot)))


def test_all_keys_of_a_fleet_are_distinct() -> None:
    made = [make("f", r) for make in PER_ROBOT for r in ("r0", "r1")]
    made += [make("f") for make in PER_FLEET]
    assert len(set(made)) == len(made) == 19
    for key in made:
        assert str(zenoh.KeyExpr(key)) == key
    # no fleet-wide key is a per-robot key (e.g. teleop/cmd is not robot "cmd" of something)
    for make in PER_FLEET:
        with pytest.raises(ValueError, match="not a per-robot key"):
            keys.robot_from_key(make("f"))
        for wildcard in PER_ROBOT.values():
            assert not zenoh.KeyExpr(wildcard("f")).intersects(zenoh.KeyExpr(make("f")))


@NO_DEADLINE
@given(fleet=ids, robot=ids)
def test_robot_from_key_inverts_every_per_robot_key(fleet: str, robot: str) -> None:
    for make in PER_ROBOT:
        key = make(fleet, robot)
        assert keys.robot_from_key(key) == robot
        assert keys.robot_from_key(zenoh.KeyExpr(key)) == robot  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "key",
    [
        "",
        "conga",
        "conga/f",
        "conga/f/mocap/r0",
        "conga/f/mocap/r0/pose/extra",
        "conga/f/mocap/*/pose",
        "conga/f/robot/r0/unknown",
        "conga/f/robot/r0/pose",
        "conga/f/truth/r0/odom",
        "conga/f/alive/robot/r0",
        "conga/f/alive/agent/r0/x",
        "conga/bad fleet/mocap/r0/pose",
        "other/f/mocap/r0/pose",
        "/conga/f/mocap/r0/pose",
        "conga/f/mocap/r 0/pose",
        "conga/f/mocap//pose",
        "conga/f/roster",
        "conga/f/clock/tick",
    ],
)
def test_robot_from_key_rejects_non_robot_keys(key: str) -> None:
    with pytest.raises(ValueError, match="not a per-robot key"):
        keys.robot_from_key(key)


@pytest.mark.parametrize("bad", BAD_IDS)
def test_bad_ids_are_rejected_with_their_name(bad: object) -> None:
    for make in PER_ROBOT:
        with pytest.raises(ValueError, match="invalid robot id"):
            make("f", bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="invalid fleet id"):
            make(bad, "r0")  # type: ignore[arg-type]
    for make_fleet in [*PER_FLEET, *PER_ROBOT.values(), keys.everything]:
        with pytest.raises(ValueError, match="invalid fleet id"):
            make_fleet(bad)  # type: ignore[arg-type]
    assert not keys.is_valid_id(bad)


def test_id_pattern_limits() -> None:
    assert keys.check_id("a" * 32) == "a" * 32
    assert all(keys.is_valid_id(c) for c in "azAZ09_-")
    accepted = {chr(c) for c in range(128) if keys.is_valid_id(chr(c))}
    expected = {chr(c) for c in itertools.chain(range(48, 58), range(65, 91), range(97, 123))}
    assert accepted == expected | {"_", "-"}
