"""Who is in the line, frame by frame: liveliness, the pose and stuck watchdogs, losing a robot,
a lost robot coming back, joining the tail, settling (the rules: :mod:`.membership`).

Every line change goes through :meth:`RosterSteps.set_order` (references follow the new spacing at
a bounded rate, :func:`conga.propagation.reorder`; the one exception is a restart's take-over,
which installs the stored references as they were) and is logged as a ``roster`` event.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

from conga.coordinator import membership as mb
from conga.coordinator.config import CoordinatorError
from conga.coordinator.state import NS_PER_S, CoreState
from conga.propagation import RobotReference, reorder

log = logging.getLogger(__name__)

_JOIN_BEHIND_M = 0.05  # a waiting robot joins once this far behind the tail's guard distance


class RosterSteps(CoreState):
    def set_order(self, order: Sequence[str], change: mb.RosterChange | None = None) -> None:
        """The one place the line order changes (start-up, losses, joins, restore).

        References of robots that stay do not jump (:func:`conga.propagation.reorder`); robots of
        the scenario that are not in ``order`` are lost (or waiting to rejoin).
        """
        ids = tuple(order)
        unknown = [rid for rid in ids if rid not in self._known]
        if unknown:
            known = ", ".join(self.cfg.robot_ids)
            raise CoordinatorError(f"robot ids {unknown} are not in the scenario; known: {known}")
        changed = ids != self._order
        if changed:
            try:
                self._prop = reorder(self._prop, ids, self._s_meas)
            except ValueError as exc:
                raise CoordinatorError(f"cannot reorder to {list(ids)}: {exc}") from exc
            self._order = ids
        self._update_states(change or mb.RosterChange(reason="order"), force=changed)

    def on_alive(self, robot_id: str, alive: bool) -> bool:
        """An agent's liveliness token appeared (True) or went (False); applied at the next frame."""
        if robot_id not in self._known:
            self._drop("unknown_robot")
            return False
        self._alive_events.append((robot_id, alive))
        return True

    def _update_states(self, change: mb.RosterChange, *, force: bool = False) -> None:
        states = mb.states_of(
            self.cfg.robot_ids,
            self._order,
            waiting=self._waiting,
            joining=self._joining,
            estop=self._estop,
        )
        if states != self._states or force:
            self._states = states
            self._roster_dirty = True
            self._events.append(mb.roster_event(self._order, states, change))

    def _lose(self, robot_id: str, reason: str) -> None:
        """Out of the line, and an obstacle where its last pose says it is (rolling to a stop)."""
        self._lost_reason[robot_id] = reason
        self._joining.discard(robot_id)
        self._waiting.discard(robot_id)
        self._stuck.forget(robot_id)
        self._park(robot_id, rolling=True)
        log.warning("robot %s lost (%s)", robot_id, reason)
        order = tuple(rid for rid in self._order if rid != robot_id)
        self.set_order(order, mb.RosterChange(reason=reason, robot=robot_id))

    def _back(self, robot_id: str, reason: str) -> None:
        """A lost robot is usable again: it waits (an obstacle, holding still) to join the tail."""
        self._waiting.add(robot_id)
        self._park(robot_id)
        self._update_states(mb.RosterChange(reason=reason, robot=robot_id))

    def _park(self, robot_id: str, *, rolling: bool = False) -> None:
        """A robot out of the line: held where its last pose is, and an obstacle there (a lost
        one may still be ``rolling``: its capsule runs on along its measured velocity)."""
        pose = self._meas.get(robot_id)
        if pose is None:
            return
        self._hold_pose[robot_id] = (pose.x_m, pose.y_m, pose.theta_rad)
        if robot_id not in self._obstacles:
            if rolling:
                self._obstacles.add(robot_id, *self._meas.motion(robot_id))
            else:
                self._obstacles.add(robot_id, (pose.x_m, pose.y_m))

    def _membership(self) -> None:
        changes, self._alive_events = self._alive_events, []
        # Liveliness is acted on at frames, so what counts is each token's state now: a token
        # lost and back between two frames (Zenoh re-routing it while peers link up, a transport
        # replaced) was never acted on and is no loss. A real restart takes a process start,
        # far longer than a frame.
        final: dict[str, bool] = {}
        for rid, alive in changes:
            final[rid] = alive
        for rid, alive in final.items():
            was = self._alive.get(rid)
            self._alive[rid] = alive
            if alive and was is True:
                if (rid, False) in changes:
                    log.info("%s: liveliness token lost and back before a frame: no loss", rid)
                continue
            if not alive and rid in self._order:
                self._lose(rid, mb.LIVELINESS)
            elif not alive and rid in self._waiting:
                self._waiting.discard(rid)
                self._lost_reason[rid] = mb.LIVELINESS
                self._update_states(mb.RosterChange(reason=mb.LIVELINESS, robot=rid))
            elif alive and was is False and rid not in self._order and rid not in self._waiting:
                self._back(rid, mb.RESTARTED)
        now = self._now_ns
        timeout_ns = round(self.cfg.pose_timeout_s * NS_PER_S)
        for rid in self._order:
            pose = self._meas.get(rid)
            seen_ns = pose.stamp_ns if pose is not None else self._first_stamp_ns or 0
            if now - seen_ns > timeout_ns:
                self._lose(rid, mb.POSE_TIMEOUT)
        self._watch_stuck()
        for rid, reason in list(self._lost_reason.items()):
            pose = self._meas.get(rid)
            back = reason == mb.POSE_TIMEOUT and rid not in self._order
            back = back and rid not in self._waiting and self._alive.get(rid) is not False
            fresh = pose is not None and now - pose.stamp_ns <= timeout_ns
            if back and fresh:
                self._back(rid, mb.POSE_BACK)

    def _watch_stuck(self) -> None:
        refs = self.s_reference_m
        for i, rid in enumerate(self._order):
            pose = self._meas.get(rid)
            if pose is None or rid not in refs:
                continue
            if self._estop:
                asked = False
            elif i == 0:
                asked = self.v_cmd_mps > 0.0 and rid not in self._capped
            else:
                asked = refs[rid] - self._s_meas[rid] > self.cfg.stuck_lead_m
            if self._stuck.update(rid, pose.x_m, pose.y_m, asked=asked, now_ns=self._now_ns):
                self._lose(rid, mb.STUCK)

    def _admit_waiting(self) -> None:
        """A waiting robot joins at the tail once the whole line has passed it."""
        guard = self.cfg.propagation.guard_m + self.cfg.propagation.guard_margin_m
        for rid in sorted(self._waiting, key=self.cfg.robot_ids.index):
            me = self._meas.get(rid)
            if me is None:
                continue
            if self._order:
                tail = self._order[-1]
                if self._s_meas[rid] > self._s_meas[tail] - guard - _JOIN_BEHIND_M:
                    continue
                # Beside a detour arc length understates distance: be clear on the ground too.
                them = self._meas.get(tail)
                if them is not None and math.hypot(me.x_m - them.x_m, me.y_m - them.y_m) < guard:
                    continue
            self._waiting.discard(rid)
            self._lost_reason.pop(rid, None)
            self._obstacles.remove(rid)
            self._hold_pose.pop(rid, None)
            if self._order:
                self._joining.add(rid)
            self.set_order((*self._order, rid), mb.RosterChange(reason=mb.JOINED, robot=rid))

    def _settle_joining(self, refs: Sequence[RobotReference]) -> None:
        """A joining robot is a follower once on its reference (``join_tol_m``) for
        ``join_hold_s``; the spacing may still be closing then (it follows while it closes)."""
        hold_ns = round(self.cfg.join_hold_s * NS_PER_S)
        for i, rid in enumerate(self._prop.order):
            if rid not in self._joining:
                continue
            pose, ref = self._meas.get(rid), refs[i]
            near = pose is not None and (
                math.hypot(pose.x_m - ref.x_m, pose.y_m - ref.y_m) < self.cfg.join_tol_m
            )
            if not near:
                self._on_reference_since.pop(rid, None)
                continue
            since = self._on_reference_since.setdefault(rid, self._now_ns)
            if self._now_ns - since >= hold_ns:
                self._joining.discard(rid)
                self._on_reference_since.pop(rid, None)
                self._update_states(mb.RosterChange(reason=mb.SETTLED, robot=rid))
