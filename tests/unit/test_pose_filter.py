from __future__ import annotations

import math

import numpy as np
import pytest

from conga.pose_filter import (
    FilterConfig,
    PoseTracker,
    correct,
    odometry_increment,
    predict,
    seed,
)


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


DT_NS = 10_000_000  # 100 Hz


def _tracker(cfg: FilterConfig | None = None) -> PoseTracker:
    return PoseTracker(cfg or FilterConfig(), u_max_mps=0.22, omega_max_radps=2.84)


def test_tracker_brings_a_delayed_measurement_forward_by_the_odometry_since_its_tick() -> None:
    # The robot drives +x at 0.2 m/s; odometry starts at the origin of its own frame, heading 0,
    # and the measurement of tick 0 (x = 1.0) arrives at tick 5 (50 ms late).
    trk = _tracker()
    for k in range(6):
        trk.on_odometry(k, k * DT_NS, (0.002 * k, 0.0, 0.0))
    assert trk.estimate is None  # nothing to predict from before a measurement
    assert trk.on_measurement(0, 0, (1.0, 0.5, math.pi / 2))
    est = trk.estimate
    assert est is not None
    # odometry moved +0.010 m along the body x axis; the body faces +y in the world
    assert (est.x_m, est.y_m, est.theta_rad) == pytest.approx((1.0, 0.51, math.pi / 2))
    trk.on_odometry(6, 6 * DT_NS, (0.012, 0.0, 0.0))
    assert trk.estimate.y_m == pytest.approx(0.512)  # type: ignore[union-attr]


def test_tracker_skips_odometry_jumps_and_a_restarted_base_frame() -> None:
    trk = _tracker()
    trk.on_odometry(0, 0, (0.0, 0.0, 0.0))
    trk.on_measurement(0, 0, (2.0, 0.0, 0.0))
    assert trk.on_odometry(1, DT_NS, (0.5, 0.0, 0.0)) == pytest.approx((0.5, 0.0, 0.0))
    assert trk.odometry_jumps == 1 and trk.estimate.x_m == 2.0  # type: ignore[union-attr]
    assert trk.on_odometry(2, 2 * DT_NS, (0.502, 0.0, 0.0)) is None  # from the new frame on
    assert trk.estimate.x_m == pytest.approx(2.002)  # type: ignore[union-attr]
    assert trk.on_odometry(2, 2 * DT_NS, (9.0, 9.0, 0.0)) is None  # a repeat is ignored
    assert trk.on_odometry(0, 3 * DT_NS, (5.0, 5.0, 0.0)) is None  # base restarted: tick 0 again
    assert trk.estimate.x_m == pytest.approx(2.002)  # type: ignore[union-attr]
    trk.on_odometry(1, 4 * DT_NS, (5.001, 5.0, 0.0))
    assert trk.estimate.x_m == pytest.approx(2.003)  # type: ignore[union-attr]


def test_tracker_smooths_uwb_noise_and_gates_outliers() -> None:
    rng = np.random.default_rng(3)
    cfg = FilterConfig.for_noise(0.1)
    trk = _tracker(cfg)
    errors = []
    for k in range(1000):  # 10 s at 0.1 m/s along x
        x = 0.001 * k
        trk.on_odometry(k, k * DT_NS, (x, 0.0, 0.0))
        meas = (x + rng.normal(0, 0.1), rng.normal(0, 0.1), rng.normal(0, 0.05))
        if k == 500:
            meas = (x + 3.0, 0.0, 0.0)  # an outlier
        if k == 200:
            rejected = trk.rejected  # (the seed is one noisy measurement: early ones may gate)
        trk.on_measurement(k, k * DT_NS, meas)
        if k >= 200:
            errors.append(trk.estimate.x_m - x)  # type: ignore[union-attr]
    assert trk.rejected - rejected == 1  # the outlier, only
    assert float(np.sqrt(np.mean(np.square(errors)))) < 0.03  # raw: 0.1


def test_tracker_with_the_optical_config_is_the_measurement() -> None:
    trk = _tracker()
    trk.on_odometry(0, 0, (0.0, 0.0, 0.0))
    trk.on_measurement(0, 0, (1.0, 2.0, 0.3))
    trk.on_odometry(1, DT_NS, (0.001, 0.0, 0.0))
    trk.on_measurement(1, DT_NS, (1.0011, 2.0, 0.3))
    est = trk.estimate
    assert est is not None
    assert (est.x_m, est.y_m, est.theta_rad) == pytest.approx((1.0011, 2.0, 0.3), abs=1e-15)
