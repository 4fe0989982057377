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

import math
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
