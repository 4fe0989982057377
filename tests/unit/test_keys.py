"""Key expressions: shapes, wildcard coverage (by Zenoh's own matcher), parsing, id checks."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import pytest
import zenoh
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from conga import keys

ids = st.from_regex(keys.ID_PATTERN, fullmatch=True)
NO_DEADLINE = settings(deadline=None)  # a shared 2-core machine: never fail on timing

PER_ROBOT: dict[Callable[[str, str], str], Callable[[str], str]] = {
    keys.odom: keys.all_odom,
    keys.command: keys.all_commands,
    keys.agent_status: keys.all_status,
    keys.agent_alive: keys.all_alive,
    keys.agent_state: keys.all_agent_state,
}
PER_FLEET: list[Callable[[str], str]] = [
    keys.frames,
    keys.references,
    keys.coordinator_status,
    keys.path,
    keys.roster,
    keys.teleop,
    keys.faults,
    keys.coordinator_alive,
]
LINE = [keys.references, keys.coordinator_status, keys.path, keys.roster]
WILDCARDS: list[Callable[[str], str]] = [*PER_ROBOT.values(), keys.line, keys.everything]
BAD_IDS = ["", "a" * 33, "a/b", "r*", "r$x", "**", "a b", "r?", "r#", "é", "r\n", "r0/", 7, None]


def ke(key: str) -> zenoh.KeyExpr:
    return zenoh.KeyExpr(key)


def test_documented_shapes() -> None:
    assert keys.frames("default") == "conga/default/loc/frames"
    assert keys.references("f") == "conga/f/line/references"
    assert keys.coordinator_status("f") == "conga/f/line/status"
    assert keys.path("f") == "conga/f/line/path"
    assert keys.roster("f") == "conga/f/line/roster"
    assert keys.teleop("f") == "conga/f/teleop/cmd"
    assert keys.faults("f") == "conga/f/faults"
    assert keys.coordinator_alive("f") == "conga/f/alive/coordinator"
    assert keys.odom("f", "r0") == "conga/f/robot/r0/odom"
    assert keys.command("f", "r0") == "conga/f/robot/r0/cmd_vel"
    assert keys.agent_status("f", "r0") == "conga/f/robot/r0/status"
    assert keys.agent_state("f", "r0") == "conga/f/robot/r0/state"
    assert keys.agent_alive("f", "r0") == "conga/f/alive/agent/r0"
    assert keys.all_odom("f") == "conga/f/robot/*/odom"
    assert keys.all_commands("f") == "conga/f/robot/*/cmd_vel"
    assert keys.all_status("f") == "conga/f/robot/*/status"
    assert keys.all_agent_state("f") == "conga/f/robot/*/state"
    assert keys.all_alive("f") == "conga/f/alive/agent/*"
    assert keys.line("f") == "conga/f/line/**"
    assert keys.everything("f") == "conga/f/**"
    assert keys.DEFAULT_FLEET == "default"


def test_the_old_per_tick_keys_are_gone() -> None:
    for name in ("pose", "truth", "tick", "reference", "all_poses", "all_truth", "all_references"):
        assert not hasattr(keys, name), name


def test_every_key_is_in_the_wiring_table() -> None:
    doc = keys.__doc__ or ""
    for make in PER_FLEET:
        assert f"``{make('F').removeprefix('conga/F/')}``" in doc, make.__name__
    for robot_key in PER_ROBOT:
        rest = robot_key("F", "R").removeprefix("conga/F/").replace("R", "<robot>")
        assert f"``{rest}``" in doc, robot_key.__name__


@NO_DEADLINE
@given(fleet=ids, robot=ids)
def test_each_key_is_canonical_and_matched_only_by_its_own_wildcard(fleet: str, robot: str) -> None:
    for make, wildcard in PER_ROBOT.items():
        key = make(fleet, robot)
        assert str(ke(key)) == key  # canonical, valid, no wildcard inside
        assert ke(wildcard(fleet)).includes(ke(key))
        assert ke(keys.everything(fleet)).includes(ke(key))
        assert not ke(keys.line(fleet)).intersects(ke(key))
        for other in PER_ROBOT.values():
            if other is not wildcard:
                assert not ke(other(fleet)).intersects(ke(key))


@NO_DEADLINE
@given(fleet=ids)
def test_the_line_wildcard_covers_what_the_coordinator_publishes_and_nothing_else(
    fleet: str,
) -> None:
    for make in PER_FLEET:
        key = make(fleet)
        assert str(ke(key)) == key
        assert ke(keys.everything(fleet)).includes(ke(key))
        assert ke(keys.line(fleet)).includes(ke(key)) == (make in LINE), make.__name__
        for wildcard in PER_ROBOT.values():
            assert not ke(wildcard(fleet)).intersects(ke(key))


@NO_DEADLINE
@given(fleet=ids, other=ids, robot=ids)
def test_wildcards_do_not_cross_fleets(fleet: str, other: str, robot: str) -> None:
    assume(fleet != other)
    mine = [make(fleet, robot) for make in PER_ROBOT] + [make(fleet) for make in PER_FLEET]
    for wildcard in WILDCARDS:
        for key in mine:
            assert not ke(wildcard(other)).intersects(ke(key))


def test_all_keys_of_a_fleet_are_distinct() -> None:
    made = [make("f", r) for make in PER_ROBOT for r in ("r0", "r1")]
    made += [make("f") for make in PER_FLEET]
    assert len(set(made)) == len(made) == 2 * len(PER_ROBOT) + len(PER_FLEET) == 18
    # no fleet-wide key is a per-robot key (e.g. teleop/cmd is not robot "cmd" of something)
    for make in PER_FLEET:
        with pytest.raises(ValueError, match="not a per-robot key"):
            keys.robot_from_key(make("f"))


@NO_DEADLINE
@given(fleet=ids, robot=ids)
def test_robot_from_key_inverts_every_per_robot_key(fleet: str, robot: str) -> None:
    for make in PER_ROBOT:
        key = make(fleet, robot)
        assert keys.robot_from_key(key) == robot
        assert keys.robot_from_key(ke(key)) == robot  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "key",
    [
        "",
        "conga",
        "conga/f",
        "conga/f/robot/r0",
        "conga/f/robot/r0/odom/extra",
        "conga/f/robot/*/odom",
        "conga/f/robot/**/odom",
        "conga/f/robot/r0/unknown",
        "conga/f/robot/r0/reference",  # the old per-robot reference key
        "conga/f/robot/r0/alive",
        "conga/f/mocap/r0/pose",  # the old pose key
        "conga/f/truth/r0/pose",
        "conga/f/alive/robot/r0",
        "conga/f/alive/agent/r0/x",
        "conga/f/alive/agent/*",
        "conga/f/alive/coordinator",
        "conga/bad fleet/robot/r0/odom",
        "conga//robot/r0/odom",
        "other/f/robot/r0/odom",
        "/conga/f/robot/r0/odom",
        "conga/f/robot/r 0/odom",
        "conga/f/robot//odom",
        "conga/f/robot/" + "r" * 33 + "/odom",
        "conga/f/loc/frames",
        "conga/f/line/references",
        "conga/f/line/roster",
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
    for make_fleet in [*PER_FLEET, *WILDCARDS]:
        with pytest.raises(ValueError, match="invalid fleet id"):
            make_fleet(bad)  # type: ignore[arg-type]
    assert not keys.is_valid_id(bad)
    with pytest.raises(ValueError, match="invalid widget id"):
        keys.check_id(bad, "widget id")


def test_id_pattern_limits() -> None:
    assert keys.check_id("a" * 32) == "a" * 32
    assert all(keys.is_valid_id(c) for c in "azAZ09_-")
    accepted = {chr(c) for c in range(128) if keys.is_valid_id(chr(c))}
    expected = {chr(c) for c in itertools.chain(range(48, 58), range(65, 91), range(97, 123))}
    assert accepted == expected | {"_", "-"}
