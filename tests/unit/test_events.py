"""Run events (conga.events): what one process writes, the report reads back; garbage reads None."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conga import events as ev

FAST = settings(deadline=None, max_examples=80)
finite = st.floats(allow_nan=False, allow_infinity=False)
names = st.text(max_size=12)

GARBAGE = [
    "",
    "not json",
    "{",
    "null",
    "[]",
    "[1, 2]",
    '"text"',
    "1.5",
    "{}",
    "r1 promoted to leader",  # a plain-text event in the wrong category
    "{'kind': 'turn'}",  # not JSON (single quotes)
    "NaN",
]


def test_categories_and_plain_text_events() -> None:
    assert ev.CATEGORIES == (
        "teleop",
        "roster",
        "obstacle",
        "path",
        "status",
        "clock",
        "fault",
        "fall",
    )
    assert ev.text(ev.PATH, "re-planned around obstacle 1") == ev.Event(
        category="path", text="re-planned around obstacle 1"
    )
    for category in ev.CATEGORIES:
        assert ev.Event(category=category, text="x").category == category


@pytest.mark.parametrize("category", ["", "Teleop", "events/teleop", "mode", "run", "falls"])
def test_unknown_categories_are_rejected(category: str) -> None:
    with pytest.raises(ValueError, match=f"unknown event category {category!r}"):
        ev.Event(category=category, text="x")
    with pytest.raises(ValueError, match="unknown event category"):
        ev.text(category, "x")


# --- teleop -------------------------------------------------------------------------------------


@FAST
@given(
    kind=st.sampled_from(ev.STEERING_KINDS),
    value=finite,
    source=names,
    rejected=st.none() | names,
)
def test_teleop_round_trip(kind: str, value: float, source: str, rejected: str | None) -> None:
    applied = ev.TeleopApplied(kind=kind, value=value, source=source, rejected=rejected)
    event = ev.teleop(applied)
    assert event.category == ev.TELEOP
    assert ev.parse_teleop(event.text) == applied
    assert ("rejected" in json.loads(event.text)) == (rejected is not None)


def test_teleop_text_is_compact_json() -> None:
    event = ev.teleop(ev.TeleopApplied(kind="turn", value=0.3, source="keyboard"))
    assert event.text == '{"kind":"turn","value":0.3,"source":"keyboard"}'
    with pytest.raises(ValueError):
        ev.teleop(ev.TeleopApplied(kind="speed", value=math.nan, source="k"))  # not valid JSON


@pytest.mark.parametrize(
    "text",
    [
        *GARBAGE,
        '{"kind": "jump", "value": 1.0}',
        '{"kind": null}',
        '{"value": 0.3}',
        '{"kind": "turn", "value": "0.3"}',
        '{"kind": "turn", "value": true}',
        '{"kind": "turn", "value": null}',
        '{"kind": "turn", "value": [0.3]}',
        '{"kind": "turn", "value": NaN}',
        '{"kind": "turn", "value": Infinity}',
        '{"kind": "turn", "value": 1e400}',
        '{"kind": ["turn"], "value": 0.3}',
    ],
)
def test_parse_teleop_returns_none_for_garbage(text: str) -> None:
    assert ev.parse_teleop(text) is None


def test_parse_teleop_fills_what_is_left_out() -> None:
    assert ev.parse_teleop('{"kind": "stop"}') == ev.TeleopApplied(
        kind="stop", value=0.0, source=""
    )
    assert ev.parse_teleop('{"kind": "speed", "value": 1, "source": 5}') == ev.TeleopApplied(
        kind="speed", value=1.0, source="5"
    )


def test_steering_keeps_applied_commands_in_order_and_skips_rejected_and_garbage() -> None:
    def text(kind: str, value: float, rejected: str | None = None) -> str:
        return ev.teleop(
            ev.TeleopApplied(kind=kind, value=value, source="k", rejected=rejected)
        ).text

    log = [
        (1.0, text("turn", 0.3)),
        (2.0, text("speed", 0.5, rejected="old_teleop")),
        (2.5, "garbage"),
        (3.0, text("speed", 0.1)),
        (4.0, text("turn", -0.2, rejected="replan_failed")),
        (5.0, text("stop", 0.0)),
        (6.0, '{"kind": "turn", "value": NaN}'),
    ]
    steering = ev.steering(log)
    assert [(t, c.kind, c.value) for t, c in steering] == [
        (1.0, "turn", 0.3),
        (3.0, "speed", 0.1),
        (5.0, "stop", 0.0),
    ]
    assert all(c.rejected is None and c.source == "k" for _, c in steering)
    assert ev.steering([]) == []


# --- roster -------------------------------------------------------------------------------------


@FAST
@given(
    order=st.lists(names, max_size=5),
    states=st.dictionaries(names, st.sampled_from(["leader", "follower", "lost", "joining"])),
    reason=names,
    robot=names,
)
def test_roster_round_trip(
    order: list[str], states: dict[str, str], reason: str, robot: str
) -> None:
    change = ev.RosterChange(
        order=tuple(order),
        leader=order[0] if order else "",
        states=states,
        reason=reason,
        robot=robot,
    )
    event = ev.roster(change)
    assert event.category == ev.ROSTER
    assert ev.parse_roster(event.text) == change


def test_roster_states_may_be_enums_and_read_back_as_text() -> None:
    from conga.messages import RobotState

    change = ev.RosterChange(
        order=("b", "c"),
        leader="b",
        states={"a": RobotState.LOST, "b": RobotState.LEADER, "c": RobotState.FOLLOWER},
        reason="lost",
        robot="a",
    )
    back = ev.parse_roster(ev.roster(change).text)
    assert back is not None
    assert back.states == {"a": "lost", "b": "leader", "c": "follower"}
    assert all(type(v) is str for v in back.states.values())
    assert (back.order, back.leader, back.reason, back.robot) == (("b", "c"), "b", "lost", "a")


@pytest.mark.parametrize(
    "text",
    [*GARBAGE, '{"order": "a,b"}', '{"order": null}', '{"order": ["a"], "states": ["a"]}'],
)
def test_parse_roster_returns_none_for_garbage(text: str) -> None:
    assert ev.parse_roster(text) is None


def test_parse_roster_fills_what_is_left_out() -> None:
    assert ev.parse_roster('{"order": ["b", "c"]}') == ev.RosterChange(
        order=("b", "c"), leader="b", states={}, reason="", robot=""
    )
    assert ev.parse_roster('{"order": []}') == ev.RosterChange(
        order=(), leader="", states={}, reason="", robot=""
    )


# --- falls and obstacles ------------------------------------------------------------------------


@FAST
@given(robot=names, t_s=finite)
def test_fall_round_trip(robot: str, t_s: float) -> None:
    event = ev.fall(robot, t_s)
    assert event.category == ev.FALL
    assert ev.parse_fall(event.text) == ev.Fall(robot_id=robot, t_s=t_s)


@pytest.mark.parametrize(
    "text",
    [
        *GARBAGE,
        '{"robot": "d1"}',
        '{"robot": "d1", "t_s": "3.5"}',
        '{"robot": "d1", "t_s": true}',
        '{"robot": "d1", "t_s": null}',
        '{"robot": 1, "t_s": 3.5}',
        '{"t_s": 3.5}',
    ],
)
def test_parse_fall_returns_none_for_garbage(text: str) -> None:
    assert ev.parse_fall(text) is None


def test_parse_fall_takes_an_integer_time() -> None:
    assert ev.parse_fall('{"robot": "d1", "t_s": 3}') == ev.Fall(robot_id="d1", t_s=3.0)


def test_obstacle_event() -> None:
    event = ev.obstacle("tb2", 1.5, -0.25, "detour")
    assert event.category == ev.OBSTACLE
    assert json.loads(event.text) == {"robot": "tb2", "x_m": 1.5, "y_m": -0.25, "action": "detour"}
    # events of one kind are not mistaken for another's
    assert ev.parse_fall(event.text) is None and ev.parse_teleop(event.text) is None
    assert ev.parse_roster(event.text) is None
    assert ev.parse_teleop(ev.fall("tb2", 1.0).text) is None
