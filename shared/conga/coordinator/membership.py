"""Who is in the line: liveliness, the pose and stuck watchdogs, and the states of the roster.

Pure bookkeeping for :class:`~conga.coordinator.core.CoordinatorCore` (no Zenoh, no clock: every
time is a frame stamp). A robot is *in the line* (``order``), *lost* (out of it: an obstacle),
or *waiting* (lost, then back: its agent restarted or its pose returned; it joins at the tail once
the whole line has passed it). A robot that joined stays *joining* until it holds its place.

Reasons a robot is declared lost (``LostReason``): its agent's liveliness token went (killed: tens
of ms; hung: after the agent's short transport lease), its pose stopped arriving for longer than
``pose_timeout_s``, or it did not move by more than ``stuck_move_m`` for ``stuck_s`` while being
asked to (the leader: a speed to drive; a follower: a reference more than ``stuck_lead_m`` ahead).
Robots held by the predecessor guard or an obstacle are not asked to move, so they are never stuck.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from conga import events
from conga.messages import RobotState

LIVELINESS = "liveliness"
POSE_TIMEOUT = "pose_timeout"
STUCK = "stuck"
RESTARTED = "restarted"
POSE_BACK = "pose_back"
JOINED = "joined"
SETTLED = "settled"


@dataclass(frozen=True, kw_only=True)
class RosterChange:
    """One membership change, for the roster event."""

    reason: str
    robot: str = ""


@dataclass
class _Still:
    x_m: float
    y_m: float
    since_ns: int | None = None


class StuckWatch:
    """Per robot: since when it has not moved while being asked to."""

    def __init__(self, *, move_m: float, stuck_ns: int) -> None:
        self._move_m = move_m
        self._stuck_ns = stuck_ns
        self._still: dict[str, _Still] = {}

    def forget(self, robot_id: str) -> None:
        self._still.pop(robot_id, None)

    def update(self, robot_id: str, x_m: float, y_m: float, *, asked: bool, now_ns: int) -> bool:
        """Feed the latest position; True once the robot counts as stuck."""
        st = self._still.get(robot_id)
        if st is None or math.hypot(x_m - st.x_m, y_m - st.y_m) > self._move_m:
            st = self._still[robot_id] = _Still(x_m=x_m, y_m=y_m)
        if not asked:
            st.since_ns = None
            return False
        if st.since_ns is None:
            st.since_ns = now_ns
        return now_ns - st.since_ns > self._stuck_ns


def states_of(
    robot_ids: Sequence[str],
    order: Sequence[str],
    *,
    waiting: frozenset[str] | set[str],
    joining: frozenset[str] | set[str],
    estop: bool,
) -> dict[str, RobotState]:
    """Every scenario robot's roster state."""
    states = {rid: RobotState.JOINING if rid in waiting else RobotState.LOST for rid in robot_ids}
    for i, rid in enumerate(order):
        if estop:
            states[rid] = RobotState.HOLD
        elif i == 0:
            states[rid] = RobotState.LEADER
        else:
            states[rid] = RobotState.JOINING if rid in joining else RobotState.FOLLOWER
    return states


def roster_event(
    order: Sequence[str], states: Mapping[str, RobotState], change: RosterChange
) -> events.Event:
    """The roster event of a membership change (the report reads order, states and reason)."""
    return events.roster(
        events.RosterChange(
            order=tuple(order),
            leader=order[0] if order else "",
            states={rid: str(state) for rid, state in states.items()},
            reason=change.reason,
            robot=change.robot,
        )
    )
