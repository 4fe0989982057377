"""Rebuilding a coordinator's state from the agents' answers (coordinator restart).

A coordinator that starts while the fleet is running asks every agent for its state
(:func:`services.robot_agent.state.query_agents`: each answers with its AgentStatus and the last
Reference, PathMessage and Roster it accepted). From the answers:

* the path: the newest PathMessage (highest ``path_id``, then stamp), rebuilt with
  ``Path.from_dicts`` (bit-identical to the one the old coordinator held);
* the line: the newest Roster's order, keeping only robots whose agent answered (a robot that
  did not answer is lost); its states give who was joining or waiting and whether estop was on;
* the propagation state: each robot's last reference ``s`` and speed. The offsets behind the
  leader are taken from where the leader is measured at the first tick
  (:func:`conga.propagation.reorder`), so every reference resumes exactly where it stopped and
  then moves at the usual bounded rates: no jump, even though the robots stood still meanwhile;
* V_cmd: the leader's last reference speed (0 means the operator had stopped the line: it stays
  stopped and ``resume`` restores the scenario speed). Teleop commands queued in the old
  coordinator are gone (teleop publishes each only once);
* message counters continue from the stored ones, so no receiver takes the new messages for
  replays.
Without any stored path (a fresh start) there is nothing to restore and the scenario's start-up
line is used.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

from conga.messages import PathMessage, Reference, RobotState, Role, Roster
from conga.path import Path, PathError
from services.robot_agent.state import AgentSnapshot

log = logging.getLogger(__name__)

_STOPPED_MPS = 1e-6


@dataclass(frozen=True, kw_only=True)
class Resume:
    """What a restarted coordinator takes over."""

    path: Path
    path_id: int
    path_seq: int
    roster_seq: int
    order: tuple[str, ...]
    waiting: frozenset[str]
    joining: frozenset[str]
    estop: bool
    stopped: bool
    speed_mps: float | None
    """The leader's last reference speed (None: unknown, keep the scenario's)."""
    references: Mapping[str, Reference]
    """The last reference of every robot in ``order`` that had one."""
    reference_seq: Mapping[str, int]
    """The last reference seq each answering robot saw (counters continue from there)."""


def from_snapshots(
    snapshots: Mapping[str, AgentSnapshot], robot_ids: tuple[str, ...]
) -> Resume | None:
    """The state to resume from, or None when no agent holds a path (nothing ran before)."""
    known = set(robot_ids)
    answered = {rid: snap for rid, snap in snapshots.items() if rid in known}
    paths = [s.path for s in answered.values() if s.path is not None]
    if not paths:
        return None
    newest: PathMessage = max(paths, key=lambda m: (m.path_id, m.stamp_ns, m.seq))
    try:
        path = Path.from_dicts(newest.segments)
    except PathError as exc:
        log.error("stored path %d cannot be rebuilt (%s): starting afresh", newest.path_id, exc)
        return None
    rosters = [s.roster for s in answered.values() if s.roster is not None]
    roster: Roster | None = max(rosters, key=lambda m: (m.stamp_ns, m.seq)) if rosters else None
    refs = {rid: s.reference for rid, s in answered.items() if s.reference is not None}
    if roster is not None:
        order = tuple(rid for rid in roster.order if rid in answered)
        states = roster.states
    else:  # no roster stored: the line order of the last references
        order = tuple(sorted(refs, key=lambda rid: (refs[rid].index, rid)))
        states = {}
    waiting = frozenset(
        rid
        for rid, st in states.items()
        if st is RobotState.JOINING and rid in answered and rid not in order
    )
    joining = frozenset(rid for rid in order if states.get(rid) is RobotState.JOINING)
    estop = bool(order) and all(states.get(rid) is RobotState.HOLD for rid in order)
    line_refs = {rid: refs[rid] for rid in order if rid in refs}
    lead = line_refs.get(order[0]) if order else None
    speed = None
    stopped = False
    if lead is not None and lead.role is Role.LEADER:
        stopped = lead.u_mps < _STOPPED_MPS
        # The roster's V_cmd, not the leader's reference speed: that is lower while the line
        # waits for a gap to close, and taking it would keep the line slow for good.
        speed = roster.speed_mps if roster is not None else None if stopped else lead.u_mps
    return Resume(
        path=path,
        path_id=newest.path_id,
        path_seq=max(m.seq for m in paths),
        roster_seq=max((m.seq for m in rosters), default=0),
        order=order,
        waiting=waiting,
        joining=joining,
        estop=estop,
        stopped=stopped,
        speed_mps=speed,
        references=line_refs,
        reference_seq={rid: ref.seq for rid, ref in refs.items()},
    )
