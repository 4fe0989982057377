"""Rebuilding a coordinator's state from the agents' answers (coordinator restart), cross-checked.

A coordinator that starts while the fleet is running asks every agent for its state
(:mod:`conga.agent_state`: each answers with its AgentStatus and the last References, PathMessage
and Roster it holds). What the agents hold came over the bus, so a bad or forged message may be
among it; nothing is taken on one agent's word when others disagree, and nothing implausible is
taken at all:

* the coordinator run to resume is the one most agents' references came from (their ``epoch``);
  paths and rosters of other runs are ignored;
* the path: the newest PathMessage of that run (highest ``path_id``, then stamp), rebuilt with
  ``Path.from_dicts`` (bit-identical to the one the old coordinator held);
* the line: the roster most agents hold (then the newest); it is used only if its spacing is the
  scenario's and its order names only robots of the scenario that answered; otherwise the order
  of the references. Its states give who was joining or waiting and whether estop was on;
* V_cmd: the roster's commanded speed, if within the slowest robot's limit (without a usable
  roster: the scenario's); 0 on the leader's reference means the operator had stopped the line:
  it stays stopped;
* the propagation state: each robot's last reference ``s`` and speed, if the speed is within its
  kind's limit. At the first frame (:meth:`~conga.coordinator.core.CoordinatorCore.on_frame`) a
  stored reference further than ``restore_tol_m`` from where the robot is measured is dropped
  (that robot starts from where it is), so every reference resumes where it stopped, without a
  jump, and a forged one does not throw a robot across the site;
* teleop commands queued in the old coordinator are gone (teleop publishes each only once).
Without any stored path (a fresh start) there is nothing to restore and the scenario's start-up
line is used.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

from conga.agent_state import AgentSnapshot
from conga.coordinator.config import CoordinatorConfig
from conga.messages import PathMessage, RobotRef, RobotState, Role, Roster
from conga.path import Path, PathError

log = logging.getLogger(__name__)

_STOPPED_MPS = 1e-6
_SPEED_SLACK = 1.5  # a stored reference speed may exceed its robot's limit this much (noise)


@dataclass(frozen=True, kw_only=True)
class Resume:
    """What a restarted coordinator takes over."""

    path: Path
    path_id: int
    order: tuple[str, ...]
    waiting: frozenset[str]
    joining: frozenset[str]
    estop: bool
    stopped: bool
    speed_mps: float | None
    """The commanded speed to resume at (None: unknown, keep the scenario's)."""
    references: Mapping[str, RobotRef]
    """The last reference of every robot in ``order`` that had a plausible one."""
    rejected: tuple[str, ...] = ()
    """What the cross-checks threw out, for the log."""


def from_snapshots(snapshots: Mapping[str, AgentSnapshot], cfg: CoordinatorConfig) -> Resume | None:
    """The state to resume from, or None when no agent holds a path (nothing ran before)."""
    known = set(cfg.robot_ids)
    answered = {rid: snap for rid, snap in snapshots.items() if rid in known}
    epochs = Counter(s.references.epoch for s in answered.values() if s.references is not None)
    epoch = epochs.most_common(1)[0][0] if epochs else None
    rejected: list[str] = []
    paths = [s.path for s in answered.values() if s.path is not None and _same(s.path.epoch, epoch)]
    if not paths:
        return None
    newest: PathMessage = max(paths, key=lambda m: (m.path_id, m.stamp_ns, m.seq))
    try:
        path = Path.from_dicts([seg.to_dict() for seg in newest.segments])
    except PathError as exc:
        log.error("stored path %d cannot be rebuilt (%s): starting afresh", newest.path_id, exc)
        return None
    refs: dict[str, RobotRef] = {}
    for rid, snap in answered.items():
        own = snap.references.of(rid) if snap.references is not None else None
        if own is None or not _same(snap.references.epoch if snap.references else None, epoch):
            continue
        limit = cfg.limits.get(rid)
        if limit is not None and abs(own.u_mps) > _SPEED_SLACK * limit.u_max_mps:
            rejected.append(f"{rid}: reference speed {own.u_mps:.3f} m/s")
            continue
        refs[rid] = own
    roster = _roster(answered, epoch, cfg, rejected)
    if roster is not None:
        order = tuple(rid for rid in roster.order if rid in answered)
        states: Mapping[str, RobotState] = roster.states
    else:  # no usable roster: the line order of the last references
        order = tuple(sorted(refs, key=lambda rid: (refs[rid].index, rid)))
        order = tuple(rid for rid in order if refs[rid].role is not Role.HOLD)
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
        # Without a roster that passed the checks: the scenario's speed (a stored reference speed
        # may be a slowed line's), unless the operator had stopped the line.
        speed = roster.speed_mps if roster is not None else None
    if speed is not None and speed > _line_limit(cfg):
        rejected.append(f"speed {speed:.3f} m/s above the line's limit {_line_limit(cfg):.3f}")
        speed = None
    return Resume(
        path=path,
        path_id=newest.path_id,
        order=order,
        waiting=waiting,
        joining=joining,
        estop=estop,
        stopped=stopped,
        speed_mps=speed,
        references=line_refs,
        rejected=tuple(rejected),
    )


def _same(epoch: int | None, wanted: int | None) -> bool:
    return wanted is None or epoch == wanted


def _line_limit(cfg: CoordinatorConfig) -> float:
    return min((lim.u_max_mps for lim in cfg.limits.values()), default=float("inf"))


def _roster(
    answered: Mapping[str, AgentSnapshot],
    epoch: int | None,
    cfg: CoordinatorConfig,
    rejected: list[str],
) -> Roster | None:
    """The roster most agents hold (then the newest), if it passes the checks."""
    held = [s.roster for s in answered.values() if s.roster is not None]
    held = [r for r in held if _same(r.epoch, epoch)]
    if not held:
        return None
    votes = Counter((r.seq, r.stamp_ns) for r in held)
    best = max(held, key=lambda r: (votes[(r.seq, r.stamp_ns)], r.stamp_ns, r.seq))
    if abs(best.spacing_m - cfg.propagation.spacing_m) > 1e-9:
        rejected.append(f"roster spacing {best.spacing_m} m (scenario {cfg.propagation.spacing_m})")
        return None
    strangers = [rid for rid in best.order if rid not in cfg.robot_ids]
    if strangers:
        rejected.append(f"roster names robots not in the scenario: {strangers}")
        return None
    return best
