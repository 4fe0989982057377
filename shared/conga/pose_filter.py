"""Complementary pose filter: predict with measured wheel odometry, correct with mocap / UWB.

Predicting with the *measured* odometry increment (not the commanded velocity) matters during a stall:
a blocked robot's wheels stop (or slip, which odometry also sees far better than the command), while a
commanded-velocity model keeps moving the estimate and the robots behind close in.

The correction blends the estimate towards each accepted measurement with a gain
``1 - exp(-dt / time_constant)`` (dt since the last correction), so the same configuration behaves the
same at any measurement rate. Measurements that disagree with the prediction by more than a gate are
rejected as outliers, unless ``max_rejections`` come in a row (then the estimate was wrong: re-seed).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, replace

from conga.geometry import rotate, wrap


@dataclass(frozen=True, kw_only=True)
class FilterConfig:
    position_tau_s: float = 0.0  # 0: trust every measurement fully (optical mocap)
    heading_tau_s: float = 0.0
    gate_m: float = 0.5
    gate_rad: float = 0.8
    max_rejections: int = 10

    def __post_init__(self) -> None:
        for name in ("position_tau_s", "heading_tau_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0 and finite, got {v}")
        for name in ("gate_m", "gate_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        if self.max_rejections < 1:
            raise ValueError(f"max_rejections must be >= 1, got {self.max_rejections}")

    @classmethod
    def for_noise(cls, noise_std_m: float) -> FilterConfig:
        """A sensible filter for a localisation system of this position noise."""
        if noise_std_m <= 0.005:
            return cls()
        # UWB-grade: average over ~0.5 s; odometry drift over that time is millimetres.
        return cls(
            position_tau_s=0.5,
            heading_tau_s=0.5,
            gate_m=max(0.5, 5 * noise_std_m),
            gate_rad=1.0,
        )


@dataclass(frozen=True, kw_only=True)
class PoseEstimate:
    x_m: float
    y_m: float
    theta_rad: float
    stamp_ns: int
    last_correction_ns: int
    rejected_in_row: int = 0


def seed(x_m: float, y_m: float, theta_rad: float, stamp_ns: int) -> PoseEstimate:
    return PoseEstimate(
        x_m=x_m, y_m=y_m, theta_rad=wrap(theta_rad), stamp_ns=stamp_ns, last_correction_ns=stamp_ns
    )


def odometry_increment(
    prev: tuple[float, float, float], curr: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Body-frame motion ``(dx, dy, dtheta)`` between two odometry poses ``(x, y, theta)``."""
    dx, dy = rotate(curr[0] - prev[0], curr[1] - prev[1], -prev[2])
    return dx, dy, wrap(curr[2] - prev[2])


def predict(
    est: PoseEstimate, increment: tuple[float, float, float], stamp_ns: int
) -> PoseEstimate:
    """Move the estimate by a body-frame odometry increment."""
    dx, dy = rotate(increment[0], increment[1], est.theta_rad)
    return replace(
        est,
        x_m=est.x_m + dx,
        y_m=est.y_m + dy,
        theta_rad=wrap(est.theta_rad + increment[2]),
        stamp_ns=max(est.stamp_ns, stamp_ns),
    )


def correct(
    est: PoseEstimate, x_m: float, y_m: float, theta_rad: float, stamp_ns: int, cfg: FilterConfig
) -> tuple[PoseEstimate, bool]:
    """Blend a measurement in; returns the new estimate and whether the measurement was accepted."""
    ex, ey = x_m - est.x_m, y_m - est.y_m
    eth = wrap(theta_rad - est.theta_rad)
    outlier = math.hypot(ex, ey) > cfg.gate_m or abs(eth) > cfg.gate_rad
    if outlier and est.rejected_in_row + 1 < cfg.max_rejections:
        return replace(est, rejected_in_row=est.rejected_in_row + 1), False
    if outlier:
        return seed(x_m, y_m, theta_rad, stamp_ns), True
    dt_s = max(0.0, (stamp_ns - est.last_correction_ns) * 1e-9)
    kp = _gain(dt_s, cfg.position_tau_s)
    kh = _gain(dt_s, cfg.heading_tau_s)
    return (
        PoseEstimate(
            x_m=est.x_m + kp * ex,
            y_m=est.y_m + kp * ey,
            theta_rad=wrap(est.theta_rad + kh * eth),
            stamp_ns=max(est.stamp_ns, stamp_ns),
            last_correction_ns=stamp_ns,
            rejected_in_row=0,
        ),
        True,
    )


def _gain(dt_s: float, tau_s: float) -> float:
    if tau_s <= 0:
        return 1.0
    return 1.0 - math.exp(-dt_s / tau_s)


XYT = tuple[float, float, float]
"""A pose as a plain ``(x, y, theta)`` triple (a :class:`conga.geometry.Pose2D` is one)."""
ODOMETRY_HISTORY_NS = 2_000_000_000
"""How much odometry a tracker keeps to bring delayed measurements forward."""
# An odometry step is used only if the base could have driven it: twice its limits, plus slack.
_ODOM_SPEED_FACTOR = 2.0
_ODOM_SLACK_M = 0.005
_ODOM_SLACK_RAD = 0.05


class PoseTracker:
    """One robot's pose estimate from its odometry and its global measurements, by their stamps.

    Odometry predicts (an increment the base could not have driven, e.g. a restarted base's new
    frame, is skipped and counted in ``odometry_jumps``); each measurement is first brought forward
    by the odometry since the instant it was measured (the localisation's latency: the odometry
    pose at that stamp is interpolated between the samples around it), then corrects through
    :func:`correct` (gated: ``rejected`` counts outliers). Odometry and measurements may come at
    different rates; their stamps must be on one clock. The robot agent tracks its own robot with
    one; the coordinator tracks every robot with one when the localisation is UWB-grade.
    """

    def __init__(self, cfg: FilterConfig, *, u_max_mps: float, omega_max_radps: float) -> None:
        if not (math.isfinite(u_max_mps) and u_max_mps > 0):
            raise ValueError(f"u_max_mps must be positive, got {u_max_mps}")
        if not (math.isfinite(omega_max_radps) and omega_max_radps > 0):
            raise ValueError(f"omega_max_radps must be positive, got {omega_max_radps}")
        self.cfg = cfg
        self._u_max = u_max_mps
        self._omega_max = omega_max_radps
        self._estimate: PoseEstimate | None = None
        self._history: deque[tuple[int, XYT]] = deque()  # (stamp_ns, odometry pose), in order
        self.rejected = 0
        """Measurements the gate rejected as outliers."""
        self.odometry_jumps = 0
        """Odometry steps too long for the base to have driven (not used to predict)."""

    @property
    def estimate(self) -> PoseEstimate | None:
        return self._estimate

    def reset_odometry(self) -> None:
        """The base's odometry starts a new frame (its driver restarted): forget the old one."""
        self._history.clear()

    def on_odometry(self, stamp_ns: int, pose: XYT) -> XYT | None:
        """Predict with the base's odometry pose measured at ``stamp_ns``; returns the increment it
        skipped as a jump (None: used, or nothing to predict from). A sample not newer than the
        last one is ignored."""
        hist = self._history
        last = hist[-1] if hist else None
        if last is not None and stamp_ns <= last[0]:
            return None
        skipped = None
        if last is not None:
            increment = odometry_increment(last[1], pose)
            if not self._drivable(increment, stamp_ns - last[0]):
                self.odometry_jumps += 1
                hist.clear()  # a new frame from here on (before any estimate too)
                skipped = increment
            elif self._estimate is not None:
                self._estimate = predict(self._estimate, increment, stamp_ns)
        hist.append((stamp_ns, (float(pose[0]), float(pose[1]), float(pose[2]))))
        while hist and stamp_ns - hist[0][0] > ODOMETRY_HISTORY_NS:
            hist.popleft()
        return skipped

    def on_measurement(self, stamp_ns: int, pose: XYT) -> bool:
        """Correct with a global measurement taken at ``stamp_ns``; False if gated out."""
        x, y, th = self._brought_forward(stamp_ns, pose)
        if self._estimate is None:
            self._estimate = seed(x, y, th, stamp_ns)
            return True
        self._estimate, accepted = correct(self._estimate, x, y, th, stamp_ns, self.cfg)
        if not accepted:
            self.rejected += 1
        return accepted

    def _drivable(self, increment: XYT, dt_ns: int) -> bool:
        if dt_ns <= 0:
            return False
        dt_s = dt_ns * 1e-9
        reach_m = _ODOM_SPEED_FACTOR * self._u_max * dt_s + _ODOM_SLACK_M
        turn_rad = _ODOM_SPEED_FACTOR * self._omega_max * dt_s + _ODOM_SLACK_RAD
        return math.hypot(increment[0], increment[1]) <= reach_m and abs(increment[2]) <= turn_rad

    def _odometry_at(self, stamp_ns: int) -> XYT | None:
        """The odometry pose at ``stamp_ns``, interpolated (None: outside the history)."""
        hist = self._history
        if not hist or stamp_ns < hist[0][0] or stamp_ns > hist[-1][0]:
            return None
        i = bisect.bisect_left(hist, stamp_ns, key=lambda item: item[0])
        t1, p1 = hist[i]
        if t1 == stamp_ns or i == 0:
            return p1
        t0, p0 = hist[i - 1]
        a = (stamp_ns - t0) / (t1 - t0)
        return (
            p0[0] + a * (p1[0] - p0[0]),
            p0[1] + a * (p1[1] - p0[1]),
            wrap(p0[2] + a * wrap(p1[2] - p0[2])),
        )

    def _brought_forward(self, stamp_ns: int, pose: XYT) -> XYT:
        then = self._odometry_at(stamp_ns)
        if then is None or self._history[-1][0] <= stamp_ns:
            return pose
        dx, dy, dth = odometry_increment(then, self._history[-1][1])
        ox, oy = rotate(dx, dy, pose[2])
        return pose[0] + ox, pose[1] + oy, wrap(pose[2] + dth)
