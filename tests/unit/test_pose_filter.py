from __future__ import annotations

import math

import numpy as np
import pytest

from conga.pose_filter import FilterConfig, correct, odometry_increment, predict, seed


def test_odometry_increment_is_body_frame() -> None:
    inc = odometry_increment((1.0, 1.0, math.pi / 2), (1.0, 1.5, math.pi / 2 + 0.1))
    assert inc == pytest.approx((0.5, 0.0, 0.1))


def test_optical_config_trusts_measurement() -> None:
    est = seed(0.0, 0.0, 0.0, 0)
    est, ok = correct(est, 0.01, -0.01, 0.02, 10_000_000, FilterConfig.for_noise(0.001))
    assert ok and (est.x_m, est.y_m, est.theta_rad) == pytest.approx((0.01, -0.01, 0.02))


def test_outlier_is_gated_then_reseeded_if_persistent() -> None:
    cfg = FilterConfig.for_noise(0.1)
    est = seed(0.0, 0.0, 0.0, 0)
    est2, ok = correct(est, 3.0, 0.0, 0.0, 20_000_000, cfg)
    assert not ok and est2.x_m == 0.0
    for k in range(cfg.max_rejections - 2):
        est2, ok = correct(est2, 3.0, 0.0, 0.0, 40_000_000 + k, cfg)
        assert not ok
    est2, ok = correct(est2, 3.0, 0.0, 0.0, 90_000_000, cfg)
    assert ok and est2.x_m == 3.0  # the estimate, not the sensor, was wrong


def simulate(stall: bool, rate_hz: float = 50.0, seconds: float = 20.0) -> tuple[float, float]:
    """RMS estimate error vs raw UWB error, robot at 0.18 m/s (or stalled: odometry reads 0)."""
    rng = np.random.default_rng(3)
    cfg = FilterConfig.for_noise(0.1)
    dt = 1.0 / rate_hz
    x = 0.0
    est = seed(0.0, 0.0, 0.0, 0)
    err, raw = [], []
    for k in range(1, int(seconds * rate_hz)):
        v = 0.0 if stall else 0.18
        x += v * dt
        est = predict(est, (v * dt, 0.0, 0.0), int(k * dt * 1e9))
        zx, zy = x + rng.normal(0, 0.1), rng.normal(0, 0.1)
        est, _ = correct(est, zx, zy, rng.normal(0, 0.05), int(k * dt * 1e9), cfg)
        if k * dt > 3.0:
            err.append(math.hypot(est.x_m - x, est.y_m))
            raw.append(math.hypot(zx - x, zy))
    return float(np.sqrt(np.mean(np.square(err)))), float(np.sqrt(np.mean(np.square(raw))))


def test_uwb_noise_is_filtered_with_measured_odometry() -> None:
    est_rms, raw_rms = simulate(stall=False)
    assert raw_rms > 0.12
    assert est_rms < 0.05 and est_rms < raw_rms / 3


def test_stalled_robot_estimate_does_not_drift() -> None:
    est_rms, _ = simulate(stall=True)
    assert est_rms < 0.05


def test_bad_config_rejected() -> None:
    with pytest.raises(ValueError, match="position_tau_s"):
        FilterConfig(position_tau_s=-1.0)
    with pytest.raises(ValueError, match="max_rejections"):
        FilterConfig(max_rejections=0)
