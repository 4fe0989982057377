"""The Laikago in mocap_sim's world: the single stepping loop, the virtual drive, falls, start-up checks.

In-process PyBullet (no Zenoh). Physics at 1 kHz, the MPC at 100 Hz, as in the scenarios. Kept to a
few seconds of simulated time: the MPC costs milliseconds per solve.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from conga import events
from conga.kinds import LAIKAGO
from conga.scenario import load
from services.report import compute_metrics, format_table
from services.report.extract import falls
from services.simulation import locomotion, world
from services.simulation.firmware import DiffDriveFirmware
from services.simulation.robots import SPAWNERS, RobotKindError, check_supported, has_fallen
from services.simulation.world import World
from services.telemetry import Telemetry, read_recording

try:
    locomotion.check_available()
except locomotion.LocomotionError as exc:  # a TurtleBot3-only install; `make test` has it
    if os.environ.get("CI"):
        raise
    pytest.skip(f"motion_imitation is not installed: {exc}", allow_module_level=True)

from services.simulation.laikago import Laikago, LaikagoError, LaikagoSpec, firmware_for

HZ = 1000.0
TICK_S = 1.0 / 120.0


class _CountingSteps:
    """Wraps pybullet.stepSimulation (as the world module sees it) and counts the calls."""

    def __init__(self) -> None:
        self.calls = 0
        self._real = p.stepSimulation

    def __call__(self, *args: object, **kwargs: object) -> None:
        self.calls += 1
        self._real(*args, **kwargs)


def _drive(
    w: World, bodies: list[tuple[object, DiffDriveFirmware]], twist: tuple[float, float], t_s: float
) -> None:
    """Tick like mocap_sim: command each firmware, hand the wheels over, step, read encoders."""
    k0 = round(w.time_s / TICK_S)
    for k in range(k0, k0 + round(t_s / TICK_S)):
        now = k * TICK_S
        for body, fw in bodies:
            fw.command(*twist, now)
            body.set_wheel_targets(*fw.wheel_targets(now))  # type: ignore[attr-defined]
        w.step(round((k + 1) * TICK_S * HZ) - round(k * TICK_S * HZ))
        for body, fw in bodies:
            fw.update_odometry(*body.wheel_angles(), w.time_s)  # type: ignore[attr-defined]


def test_two_kinds_in_one_world_advance_the_same_sim_time(monkeypatch: pytest.MonkeyPatch) -> None:
    counter = _CountingSteps()
    with World(dt_s=1.0 / HZ) as w:
        monkeypatch.setattr(world.p, "stepSimulation", counter)
        tb3, tb3_fw = SPAWNERS["turtlebot3"](w, "tb", (0.0, 2.0, 0.0))
        dog, dog_fw = SPAWNERS["laikago"](w, "dog", (0.0, 0.0, 0.0))
        assert counter.calls == 0, "building a Laikago must not step the shared world"
        w.add(tb3)
        w.add(dog)
        w.step(200)  # mocap_sim's settle period
        assert isinstance(dog, Laikago)
        assert counter.calls == 200 and dog.time_s == pytest.approx(w.time_s)
        x0_tb3, x0_dog = tb3.truth()[0], dog.truth()[0]
        _drive(w, [(tb3, tb3_fw), (dog, dog_fw)], (0.2, 0.0), 2.0)
        # One stepSimulation per world step, whatever the number of robots, and both robots'
        # clocks are the world's: the Laikago's controller clock and the TB3's distance.
        assert counter.calls == w.steps == round(2.2 * HZ)
        assert dog.time_s == pytest.approx(w.time_s)
        moved_tb3 = tb3.truth()[0] - x0_tb3
        assert moved_tb3 == pytest.approx(0.2 * 2.0, abs=0.03)  # ramps up in 0.07 s
        assert 0.2 < dog.truth()[0] - x0_dog < 0.4  # walking, starting from a stand
        assert not dog.fallen and dog.body_height_m > 0.35


def test_a_laikago_walks_the_twist_it_is_commanded() -> None:
    with World(dt_s=1.0 / HZ) as w:
        dog, fw = SPAWNERS["laikago"](w, "dog", (1.0, -1.0, 0.5))
        w.add(dog)
        w.step(200)
        x, y, th = dog.truth()
        fw.reset_odometry(x_m=x, y_m=y, theta_rad=th)
        fw.update_odometry(*dog.wheel_angles(), w.time_s)  # the encoders' reference reading
        _drive(w, [(dog, fw)], (0.3, 0.5), 1.0)  # the gait and the ramp get going
        yaws, speeds = [], []
        for _ in range(24):  # 2 s, sampled every 1/12 s
            _drive(w, [(dog, fw)], (0.3, 0.5), 1.0 / 12.0)
            yaws.append(dog.truth()[2])
            speeds.append(dog.truth_twist()[0])
        assert not dog.fallen
        omega = (np.unwrap(yaws)[-1] - yaws[0]) / (23.0 / 12.0)
        assert omega == pytest.approx(0.5, rel=0.1)  # measured: 2-6 % low
        assert np.mean(speeds) == pytest.approx(0.3, abs=0.03)  # bias compensated
        odom = fw.odometry
        x, y, th = dog.truth()
        # Leg odometry (virtual encoders) dead-reckons the 3 s walk to within a few centimetres.
        assert math.hypot(odom.x_m - x, odom.y_m - y) < 0.05
        assert abs(math.remainder(odom.theta_rad - th, 2 * math.pi)) < 0.05


def test_the_virtual_drive_is_the_twist_and_the_firmware_clips_to_the_laikago_limits() -> None:
    spec = LaikagoSpec()
    fw = firmware_for(spec)
    with World(dt_s=1.0 / HZ) as w:
        dog = Laikago("dog", w.client_id, dt_s=w.dt_s, spec=spec)
        for twist in [(0.3, 0.0), (0.0, -0.8), (0.21, 0.45)]:
            fw.command(*twist, 0.0)
            dog.set_wheel_targets(*fw.wheel_targets(0.0))
            assert dog._target == pytest.approx(twist, abs=1e-12)
        clipped = fw.command(2.0, 0.5, 0.0)  # one common factor keeps the curvature
        assert clipped.u_mps == pytest.approx(LAIKAGO.limits.u_max_mps)
        assert clipped.omega_radps / clipped.u_mps == pytest.approx(0.25)
        fw.command(0.3, 0.0, 0.0)
        assert fw.wheel_targets(0.6) == (0.0, 0.0)  # the 0.5 s dead-man, like the TB3 firmware
        assert fw.timeout_count == 1


def test_a_laikago_whose_motors_are_cut_falls_and_says_so() -> None:
    with World(dt_s=1.0 / HZ) as w:
        dog = Laikago("dog", w.client_id, dt_s=w.dt_s)
        w.add(dog)
        w.step(300)
        assert not has_fallen(dog) and dog.body_height_m > 0.4
        dog._loco.stop_motors()
        w.step(1500)
        assert has_fallen(dog) and dog.body_height_m < LaikagoSpec().fall_height_m
        assert dog.fell_at_s is not None and 0.3 < dog.fell_at_s < 1.8


def test_laikago_start_up_checks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    text = (
        '[fleet]\nspacing_m = 1.2\nspeed_mps = 0.2\n[[robots]]\nid = "tb"\n'
        '[[robots]]\nid = "dog"\nkind = "laikago"\n[run]\nphysics_hz = {hz}\n'
    )
    scenario = tmp_path / "s.toml"
    scenario.write_text(text.format(hz=1000.0))
    check_supported(load(scenario))  # a mixed line at 1 kHz is fine
    scenario.write_text(text.format(hz=240.0))
    with pytest.raises(RobotKindError, match=r"robot 'dog' is a laikago: .*got 240"):
        check_supported(load(scenario))
    with World(dt_s=1.0 / 240.0) as w, pytest.raises(LaikagoError, match="physics_hz >= 400"):
        Laikago("dog", w.client_id, dt_s=w.dt_s)

    def missing() -> None:
        raise locomotion.LocomotionError(locomotion.INSTALL_HINT)

    monkeypatch.setattr(locomotion, "check_available", missing)
    scenario.write_text(text.format(hz=1000.0))
    with pytest.raises(RobotKindError, match=r"robot 'dog' is a laikago: .*make laikago"):
        check_supported(load(scenario))
    with pytest.raises(LaikagoError, match="u_offset_mps"):
        dataclasses.replace(LaikagoSpec(), u_offset_mps=math.nan)


def test_a_fall_is_a_reported_failure(tmp_path: Path) -> None:
    scenario = tmp_path / "s.toml"
    scenario.write_text(
        '[fleet]\nspacing_m = 1.2\nspeed_mps = 0.3\n[[robots]]\nid = "dog0"\nkind = "laikago"\n'
        '[[robots]]\nid = "dog1"\nkind = "laikago"\n'
    )
    rrd = tmp_path / "mocap_sim.rrd"
    tel = Telemetry(run_id="fall-test", process="mocap_sim", rrd_path=rrd)
    for k in range(40):  # 4 s at 10 Hz: both robots on their references
        tel.set_time(k * 100_000_000)
        for i, rid in enumerate(("dog0", "dog1")):
            x = 0.03 * k - 1.2 * i
            tel.log_truth(rid, x, 0.0, 0.0)
            tel.log_reference(rid, x, 0.0, 0.0, x + 2.4)
        if k == 15:
            fall = events.fall("dog1", 1.5)  # what mocap_sim's loop logs
            tel.log_event(fall.category, fall.text)
            tel.log_event("fault", "mocap dropout dog0 until 2.000 s")
    tel.close()
    rec = read_recording(rrd)
    assert falls(rec, ("dog0", "dog1")) == {"dog1": pytest.approx(1.5)}
    metrics = compute_metrics(rec, load(scenario), "lockstep")
    assert metrics["robots"]["dog1"]["fell"] is True
    assert metrics["robots"]["dog1"]["fell_at_s"] == pytest.approx(1.5)
    assert metrics["robots"]["dog0"]["fell"] is False
    lines = format_table(metrics).splitlines()
    assert "FAILURE: dog1 (laikago) fell at 1.50 s" in lines
    assert not any("dog0" in line and "FAILURE" in line for line in lines)
