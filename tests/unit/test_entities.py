"""Rerun entity paths (conga.entities): the documented layout, built only from valid parts."""

from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conga import entities as en
from conga import events

parts = st.from_regex(r"[A-Za-z0-9_\-]+", fullmatch=True)
BAD_PARTS = ["", "a/b", "a b", "r.0", "é", "r*", "/", "r\n", "r0/", "..", "a:b"]


def test_the_documented_paths() -> None:
    doc = en.__doc__ or ""
    built = {
        en.WORLD: "world",
        en.GROUND: "world/ground",
        en.PATH: "world/path",
        en.world_robot("tb1", "truth"): "world/robots/tb1/truth",
        en.world_robot("tb1", "trail"): "world/robots/tb1/trail",
        en.world_robot("tb1", "measured"): "world/robots/tb1/measured",
        en.world_robot("tb1", "reference"): "world/robots/tb1/reference",
        en.robot_series("tb1", "truth", "x"): "robots/tb1/truth/x",
        en.robot_series("tb1", "measured", "theta"): "robots/tb1/measured/theta",
        en.robot_series("tb1", "reference", "s"): "robots/tb1/reference/s",
        en.robot_series("tb1", "errors", "e3"): "robots/tb1/errors/e3",
        en.robot_series("tb1", "cmd", "omega"): "robots/tb1/cmd/omega",
        en.robot_group("tb1", "errors"): "robots/tb1/errors",
        en.s_measured("tb1"): "robots/tb1/s_measured",
        en.spacing("tb1"): "spacing/tb1",
        en.V_CMD: "fleet/v_cmd",
        en.V_LINE: "fleet/v_line",
        en.LATENCY: "latency/pose_to_cmd_ms",
        en.DEADLINE_MISSES: "meta/deadline_misses",
        en.LOST_COMMANDS: "meta/lost_commands",
        en.event("roster"): "events/roster",
        en.process("robot_agent_tb1"): "meta/process/robot_agent_tb1",
    }
    for entity, expected in built.items():
        assert entity == expected
        assert en.check(entity) == entity
    # every documented row is one of these (with <id>, <category>, <process> as placeholders)
    for row in (
        "world/robots/<id>/truth",
        "robots/<id>/s_measured",
        "spacing/<id>",
        "fleet/v_cmd, fleet/v_line",
        "latency/pose_to_cmd_ms",
        "meta/deadline_misses",
        "events/<category>",
        "meta/process/<process>",
    ):
        assert row in doc, row


def test_every_event_category_is_an_entity() -> None:
    for category in events.CATEGORIES:
        assert en.event(category) == f"events/{category}"


@settings(deadline=None, max_examples=60)
@given(robot=parts, name=parts)
def test_any_valid_part_builds_a_checkable_path(robot: str, name: str) -> None:
    for entity in (
        en.world_robot(robot, "measured"),
        en.robot_series(robot, "cmd", name),
        en.robot_group(robot, "truth"),
        en.s_measured(robot),
        en.spacing(robot),
        en.event(name),
        en.process(name),
    ):
        assert en.check(entity) == entity
        assert robot in entity.split("/") or name in entity.split("/")
    assert en.robot_of_spacing(en.spacing(robot)) == robot
    assert en.part(robot, "robot id") == robot


@pytest.mark.parametrize("bad", BAD_PARTS)
def test_bad_parts_are_rejected_naming_what_they_are(bad: str) -> None:
    for build, what in [
        (lambda: en.world_robot(bad, "truth"), "robot id"),
        (lambda: en.robot_series(bad, "errors", "e1"), "robot id"),
        (lambda: en.robot_series("tb1", "errors", bad), "series name"),
        (lambda: en.robot_group(bad, "cmd"), "robot id"),
        (lambda: en.s_measured(bad), "robot id"),
        (lambda: en.spacing(bad), "robot id"),
        (lambda: en.event(bad), "event category"),
        (lambda: en.process(bad), "process name"),
        (lambda: en.part(bad, "widget"), "widget"),
    ]:
        with pytest.raises(en.EntityError, match=re.escape(f"{what} {bad!r} is not usable")):
            build()
    assert issubclass(en.EntityError, ValueError)


@pytest.mark.parametrize(
    "entity", ["", "/world", "world/", "world//path", "robots/tb 1/cmd/u", "spacing/é", "a/./b"]
)
def test_check_rejects_a_path_with_a_bad_part(entity: str) -> None:
    with pytest.raises(en.EntityError, match="part"):
        en.check(entity)


@pytest.mark.parametrize(
    ("entity", "robot"),
    [
        ("spacing/tb1", "tb1"),
        ("spacing/A-z_9", "A-z_9"),
        ("spacing/", None),
        ("spacing", None),
        ("spacing/tb1/x", None),
        ("spacing/tb 1", None),
        ("spacings/tb1", None),
        ("robots/tb1/errors/e1", None),
        ("/spacing/tb1", None),
        ("fleet/v_cmd", None),
    ],
)
def test_robot_of_spacing(entity: str, robot: str | None) -> None:
    assert en.robot_of_spacing(entity) == robot
