"""Where the coordinator believes each robot is: its newest pose, a short history, and (for
UWB-grade localisation) a filtered pose.

The history gives a lost robot's position and velocity (a least-squares line through the last
0.3 s: two poses one frame apart would turn 1 mm of noise into 0.2 m/s) and a standing robot's
median position (robust to an outlier). With ``cfg.filters_poses`` each robot also has a
:class:`conga.pose_filter.PoseTracker`: odometry predicts as it arrives; the newest pose corrects
at the frame (:meth:`Measured.filter`), brought forward by the odometry since it was measured (by
stamps), so a measurement is not moved on by motion it already shows.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from typing import NamedTuple

import numpy as np

from conga.coordinator.config import CoordinatorConfig
from conga.messages import Odometry
from conga.pose_filter import PoseTracker

_NS_PER_S = 1_000_000_000
_HISTORY_POSES = 128
_VELOCITY_WINDOW_NS = 300_000_000
_MAX_COAST_MPS = 0.3  # a lost robot's velocity estimate is clipped to this (noisy localisation)
_MEDIAN_POSES = 15
_ANY_MPS, _ANY_RADPS = 10.0, 20.0  # odometry plausibility for a robot of unknown limits

XY = tuple[float, float]


class Seen(NamedTuple):
    """A robot's pose as measured at ``stamp_ns`` (one frame's body)."""

    x_m: float
    y_m: float
    theta_rad: float
    stamp_ns: int


class Measured:
    """Poses and filtered poses of the fleet's robots (known ids are checked by the caller)."""

    def __init__(self, cfg: CoordinatorConfig) -> None:
        self._cfg = cfg
        self._poses: dict[str, Seen] = {}
        self._history: dict[str, deque[Seen]] = {}
        self._trackers: dict[str, PoseTracker] = {}
        self._unfiltered: dict[str, Seen] = {}
        self._odom_epoch: dict[str, int] = {}

    def __contains__(self, robot_id: object) -> bool:
        return robot_id in self._poses

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._poses))

    def get(self, robot_id: str) -> Seen | None:
        """The newest measured pose (unfiltered)."""
        return self._poses.get(robot_id)

    def add_pose(self, robot_id: str, pose: Seen) -> bool:
        """Keep ``pose``; False if it is older than the newest one held (a replay)."""
        last = self._poses.get(robot_id)
        if last is not None and pose.stamp_ns < last.stamp_ns:
            return False
        hist = self._history.setdefault(robot_id, deque(maxlen=_HISTORY_POSES))
        if hist and hist[-1].stamp_ns == pose.stamp_ns:
            hist.pop()
        hist.append(pose)
        self._poses[robot_id] = pose
        if self._cfg.filters_poses:
            self._unfiltered[robot_id] = pose
        return True

    def add_odometry(self, odom: Odometry) -> None:
        if self._cfg.filters_poses:
            tracker = self._tracker(odom.robot_id)
            if self._odom_epoch.get(odom.robot_id, odom.epoch) != odom.epoch:
                tracker.reset_odometry()  # the base restarted: a new odometry frame
            self._odom_epoch[odom.robot_id] = odom.epoch
            tracker.on_odometry(odom.stamp_ns, (odom.x_m, odom.y_m, odom.theta_rad))

    def filter(self) -> None:
        """Correct each robot's filtered pose with its newest pose since the last call."""
        for rid, pose in self._unfiltered.items():
            self._tracker(rid).on_measurement(pose.stamp_ns, (pose.x_m, pose.y_m, pose.theta_rad))
        self._unfiltered.clear()

    def xy(self, robot_id: str) -> XY:
        """Where a robot is for projecting onto the path: filtered, or as measured."""
        tracker = self._trackers.get(robot_id)
        est = None if tracker is None else tracker.estimate
        if est is not None:
            return est.x_m, est.y_m
        pose = self._poses[robot_id]
        return pose.x_m, pose.y_m

    def motion(self, robot_id: str) -> tuple[XY, XY]:
        """Position now and velocity from the last 0.3 s of poses (clipped to 0.3 m/s). Too few
        poses: the latest one, at rest."""
        hist = self._history[robot_id]
        newest = hist[-1]
        recent = [p for p in hist if newest.stamp_ns - p.stamp_ns <= _VELOCITY_WINDOW_NS]
        t = np.array([(p.stamp_ns - newest.stamp_ns) / _NS_PER_S for p in recent])
        if len(recent) < 3 or float(t[-1] - t[0]) < 0.5e-9 * _VELOCITY_WINDOW_NS:
            return (newest.x_m, newest.y_m), (0.0, 0.0)
        xy = np.array([(p.x_m, p.y_m) for p in recent])
        tc = t - t.mean()
        v = (tc @ (xy - xy.mean(axis=0))) / float(tc @ tc)
        at = xy.mean(axis=0) - t.mean() * v  # the line at t = 0 (the newest stamp)
        speed = float(np.hypot(*v))
        if speed > _MAX_COAST_MPS:
            v *= _MAX_COAST_MPS / speed
        return (float(at[0]), float(at[1])), (float(v[0]), float(v[1]))

    def median_xy(self, robot_id: str) -> XY:
        """Where a standing robot is: the median of its last poses (robust to an outlier)."""
        hist = list(self._history[robot_id])[-_MEDIAN_POSES:]
        xy = np.median(np.array([(p.x_m, p.y_m) for p in hist]), axis=0)
        return (float(xy[0]), float(xy[1]))

    def _tracker(self, robot_id: str) -> PoseTracker:
        tracker = self._trackers.get(robot_id)
        if tracker is None:
            lim = self._cfg.limits.get(robot_id)
            u_max, w_max = (lim.u_max_mps, lim.omega_max_radps) if lim else (_ANY_MPS, _ANY_RADPS)
            tracker = self._trackers[robot_id] = PoseTracker(
                self._cfg.pose_filter, u_max_mps=u_max, omega_max_radps=w_max
            )
        return tracker
