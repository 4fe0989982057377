from __future__ import annotations

import math

import numpy as np
import pytest

from conga.geometry import Pose2D, rotate, wrap
from conga.pose_filter import (
    ODOMETRY_HISTORY_NS,
    FilterConfig,
    PoseTracker,
    correct,
    odometry_increment,
    predict,
    seed,
)

MS = 1_000_000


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
    with pytest.raises(ValueError, match="gate_m"):
        FilterConfig(gate_m=0.0)
    with pytest.raises(ValueError, match="u_max_mps"):
        PoseTracker(FilterConfig(), u_max_mps=0.0, omega_max_radps=1.0)
    with pytest.raises(ValueError, match="omega_max_radps"):
        PoseTracker(FilterConfig(), u_max_mps=1.0, omega_max_radps=math.nan)


DT_NS = 10 * MS  # 100 Hz


def _tracker(cfg: FilterConfig | None = None) -> PoseTracker:
    return PoseTracker(cfg or FilterConfig(), u_max_mps=0.22, omega_max_radps=2.84)


def _xyt(trk: PoseTracker) -> tuple[float, float, float]:
    est = trk.estimate
    assert est is not None
    return est.x_m, est.y_m, est.theta_rad


def test_tracker_brings_a_delayed_measurement_forward_by_the_odometry_since_its_stamp() -> None:
    # The robot drives +x at 0.2 m/s; odometry starts at the origin of its own frame, heading 0,
    # and the measurement taken at 0 ms (x = 1.0) arrives after the odometry of 50 ms.
    trk = _tracker()
    for k in range(6):
        assert trk.on_odometry(k * DT_NS, (0.002 * k, 0.0, 0.0)) is None
    assert trk.estimate is None  # nothing to predict from before a measurement
    assert trk.on_measurement(0, Pose2D(1.0, 0.5, math.pi / 2))
    # odometry moved +0.010 m along the body x axis; the body faces +y in the world
    assert _xyt(trk) == pytest.approx((1.0, 0.51, math.pi / 2))
    trk.on_odometry(6 * DT_NS, (0.012, 0.0, 0.0))
    assert _xyt(trk)[1] == pytest.approx(0.512)


def test_tracker_skips_odometry_jumps_and_a_restarted_base_frame() -> None:
    trk = _tracker()
    trk.on_odometry(0, (0.0, 0.0, 0.0))
    trk.on_measurement(0, (2.0, 0.0, 0.0))
    assert trk.on_odometry(DT_NS, (0.5, 0.0, 0.0)) == pytest.approx((0.5, 0.0, 0.0))
    assert trk.odometry_jumps == 1 and _xyt(trk)[0] == 2.0
    assert trk.on_odometry(2 * DT_NS, (0.502, 0.0, 0.0)) is None  # from the new frame on
    assert _xyt(trk)[0] == pytest.approx(2.002)
    assert trk.on_odometry(2 * DT_NS, (9.0, 9.0, 0.0)) is None  # a repeated stamp is ignored
    assert trk.on_odometry(DT_NS, (9.0, 9.0, 0.0)) is None  # and so is an older one
    assert _xyt(trk)[0] == pytest.approx(2.002) and trk.odometry_jumps == 1
    # A restarted base: its driver says so, and the new frame's first sample only anchors.
    trk.reset_odometry()
    assert trk.on_odometry(3 * DT_NS, (5.0, 5.0, 0.0)) is None
    assert _xyt(trk)[0] == pytest.approx(2.002) and trk.odometry_jumps == 1
    trk.on_odometry(4 * DT_NS, (5.001, 5.0, 0.0))
    assert _xyt(trk)[0] == pytest.approx(2.003)
    # A restart nobody announced is a jump: skipped and counted, then followed.
    assert trk.on_odometry(5 * DT_NS, (0.0, 0.0, 1.0)) == pytest.approx(
        odometry_increment((5.001, 5.0, 0.0), (0.0, 0.0, 1.0))
    )
    assert trk.odometry_jumps == 2 and _xyt(trk) == pytest.approx((2.003, 0.0, 0.0))
    trk.on_odometry(6 * DT_NS, (0.0, 0.0, 1.01))
    assert _xyt(trk) == pytest.approx((2.003, 0.0, 0.01))


def test_tracker_smooths_uwb_noise_and_gates_outliers() -> None:
    rng = np.random.default_rng(3)
    cfg = FilterConfig.for_noise(0.1)
    trk = _tracker(cfg)
    errors = []
    rejected = 0
    for k in range(1000):  # 10 s at 0.1 m/s along x
        x = 0.001 * k
        trk.on_odometry(k * DT_NS, (x, 0.0, 0.0))
        meas = (x + rng.normal(0, 0.1), rng.normal(0, 0.1), rng.normal(0, 0.05))
        if k == 500:
            meas = (x + 3.0, 0.0, 0.0)  # an outlier
        if k == 200:
            rejected = trk.rejected  # (the seed is one noisy measurement: early ones may gate)
        trk.on_measurement(k * DT_NS, meas)
        if k >= 200:
            errors.append(_xyt(trk)[0] - x)
    assert trk.rejected - rejected == 1  # the outlier, only
    assert float(np.sqrt(np.mean(np.square(errors)))) < 0.03  # raw: 0.1


def test_tracker_with_the_optical_config_is_the_measurement() -> None:
    trk = _tracker()
    trk.on_odometry(0, (0.0, 0.0, 0.0))
    trk.on_measurement(0, (1.0, 2.0, 0.3))
    trk.on_odometry(DT_NS, (0.001, 0.0, 0.0))
    trk.on_measurement(DT_NS, (1.0011, 2.0, 0.3))
    assert _xyt(trk) == pytest.approx((1.0011, 2.0, 0.3), abs=1e-15)


# --- stamps: different rates, latency, interpolation, old measurements ---------------------------

V_MPS, OMEGA_RADPS = 0.2, 0.5
START = Pose2D(1.0, 2.0, 0.3)


def truth(t_s: float) -> Pose2D:
    """A unicycle driving an arc from START."""
    th = START.theta_rad + OMEGA_RADPS * t_s
    r = V_MPS / OMEGA_RADPS
    return Pose2D(
        START.x_m + r * (math.sin(th) - math.sin(START.theta_rad)),
        START.y_m - r * (math.cos(th) - math.cos(START.theta_rad)),
        wrap(th),
    )


def odometry(t_s: float) -> Pose2D:
    """The base's odometry: the same motion in its own frame (origin where it started, heading 0)."""
    x, y, th = truth(t_s)
    dx, dy = rotate(x - START.x_m, y - START.y_m, -START.theta_rad)
    return Pose2D(dx, dy, wrap(th - START.theta_rad))


def test_a_late_measurement_at_another_rate_is_brought_to_the_present() -> None:
    # Odometry at 200 Hz, mocap at 50 Hz with stamps between odometry samples (7 ms past each
    # 20 ms), every measurement delivered 20 ms after it was taken.
    odom_ns, meas_ns, latency_ns = 5 * MS, 20 * MS, 20 * MS
    events = [(k * odom_ns, 0, k * odom_ns) for k in range(2000)]  # 10 s
    events += [(j * meas_ns + 7 * MS + latency_ns, 1, j * meas_ns + 7 * MS) for j in range(495)]
    trk = _tracker()
    newest_ns = 0
    est_err, raw_err, est_heading, raw_heading = [], [], [], []
    for _, kind, stamp in sorted(events):
        if kind == 0:
            assert trk.on_odometry(stamp, odometry(stamp * 1e-9)) is None
            newest_ns = stamp
            continue
        z = truth(stamp * 1e-9)
        assert trk.on_measurement(stamp, z)
        now = truth(newest_ns * 1e-9)  # what the robot is doing when the measurement arrives
        x, y, th = _xyt(trk)
        est_err.append(math.hypot(x - now.x_m, y - now.y_m))
        raw_err.append(math.hypot(z.x_m - now.x_m, z.y_m - now.y_m))
        est_heading.append(abs(wrap(th - now.theta_rad)))
        raw_heading.append(abs(wrap(z.theta_rad - now.theta_rad)))
    assert len(est_err) == 495 and trk.odometry_jumps == 0 and trk.rejected == 0
    # the raw measurement is 18 ms old when used: 3.6 mm and 9 mrad behind
    assert min(raw_err) == pytest.approx(V_MPS * 0.018, rel=1e-3)
    assert min(raw_heading) == pytest.approx(OMEGA_RADPS * 0.018, rel=1e-6)
    # brought forward by interpolated odometry it is within a micrometre of the truth
    assert max(est_err) < 1e-6 and max(est_err) < min(raw_err) / 1000
    assert max(est_heading) < 1e-9


def test_a_measurement_between_two_odometry_samples_is_interpolated() -> None:
    def measured(stamp_ns: int, pose: tuple[float, float, float]) -> tuple[float, float, float]:
        trk = _tracker()
        for k, x in enumerate((0.0, 0.002, 0.004)):  # +x at 0.2 m/s, samples every 10 ms
            trk.on_odometry(k * DT_NS, (x, 0.0, 0.0))
        assert trk.on_measurement(stamp_ns, pose)
        return _xyt(trk)

    # midway between 0 and 10 ms the odometry read 0.001: 0.003 m more to the newest sample
    assert measured(5 * MS, (1.0, 0.0, 0.0)) == pytest.approx((1.003, 0.0, 0.0), abs=1e-12)
    # three quarters between 10 and 20 ms: 0.0035, so 0.0005 m more, along the measured heading
    assert measured(17_500_000, (1.0, 0.0, math.pi / 2)) == pytest.approx(
        (1.0, 0.0005, math.pi / 2), abs=1e-12
    )
    # on a sample: that sample
    assert measured(DT_NS, (1.0, 0.0, 0.0)) == pytest.approx((1.002, 0.0, 0.0), abs=1e-12)


def test_heading_is_interpolated_across_the_wrap() -> None:
    trk = _tracker()
    trk.on_odometry(0, (0.0, 0.0, math.pi - 0.01))
    trk.on_odometry(DT_NS, (0.0, 0.0, -math.pi + 0.01))  # a 0.02 rad turn left across ±pi
    assert trk.odometry_jumps == 0
    assert trk.on_measurement(5 * MS, (0.0, 0.0, 1.0))  # midway: 0.01 rad of turn still to come
    assert _xyt(trk)[2] == pytest.approx(1.01, abs=1e-12)


def test_a_measurement_outside_the_odometry_history_is_used_as_is() -> None:
    trk = _tracker()
    for k in range(301):  # 3 s at 100 Hz along +x at 0.1 m/s
        trk.on_odometry(k * DT_NS, (0.001 * k, 0.0, 0.0))
    oldest_kept_ns = 300 * DT_NS - ODOMETRY_HISTORY_NS
    assert oldest_kept_ns == 1_000 * MS
    assert trk.on_measurement(oldest_kept_ns - DT_NS, (5.0, 5.0, 0.0))  # older than the history
    assert _xyt(trk) == (5.0, 5.0, 0.0)
    trk = _tracker()
    for k in range(301):
        trk.on_odometry(k * DT_NS, (0.001 * k, 0.0, 0.0))
    assert trk.on_measurement(oldest_kept_ns, (5.0, 5.0, 0.0))  # the oldest kept: 2 s forward
    assert _xyt(trk) == pytest.approx((5.2, 5.0, 0.0), abs=1e-12)
    trk = _tracker()
    trk.on_odometry(0, (0.0, 0.0, 0.0))
    assert trk.on_measurement(DT_NS, (5.0, 5.0, 0.1))  # newer than any odometry
    assert _xyt(trk) == pytest.approx((5.0, 5.0, 0.1), abs=1e-15)
    trk = _tracker()
    assert trk.on_measurement(DT_NS, (5.0, 5.0, 0.1))  # no odometry at all
    assert _xyt(trk) == pytest.approx((5.0, 5.0, 0.1), abs=1e-15)


def test_an_odometry_jump_before_the_first_measurement_is_not_used() -> None:
    trk = _tracker()
    trk.on_odometry(0, (0.0, 0.0, 0.0))
    trk.on_odometry(DT_NS, (5.0, 5.0, 0.0))  # the base restarted in a new frame
    assert trk.on_measurement(0, (1.0, 1.0, 0.0))
    assert trk.odometry_jumps == 1
    assert _xyt(trk) == pytest.approx((1.0, 1.0, 0.0))
