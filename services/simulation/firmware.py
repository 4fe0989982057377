"""The robot base's own controller, as a TurtleBot3's OpenCR board runs it: twist in, wheels out.

Numbers in, numbers out, no pybullet, so it is unit-testable. Per cycle the simulator calls
`command()` when a velocity command arrives, `wheel_targets(now_s)` to drive the motors, and
`update_odometry(left_rad, right_rad, now_s)` with the encoder angles.

Clipping scales u and omega by one common factor, so the commanded curvature (the path) survives
saturation: first to |u| <= u_max and |omega| <= omega_max, then so that neither wheel exceeds its
speed limit. A command older than `cmd_timeout_s` stops the wheels (the firmware's dead-man).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from conga.messages import Odometry

TB3_TICKS_PER_REV = 4096  # XL430 Dynamixel position resolution


class FirmwareError(ValueError):
    """A bad firmware parameter or a non-finite command, encoder angle or time."""


@dataclass(frozen=True, kw_only=True)
class Twist:
    """A body twist: forward speed and yaw rate."""

    u_mps: float
    omega_radps: float


@dataclass(frozen=True, kw_only=True)
class OdometryState:
    """Dead-reckoned pose in the odometry frame and the speeds measured over the last interval."""

    x_m: float
    y_m: float
    theta_rad: float  # wrapped to (-pi, pi]
    v_mps: float
    omega_radps: float
    stamp_s: float
    distance_m: float  # path length travelled by the axle midpoint since the last reset

    def message(self, robot_id: str, *, seq: int, stamp_ns: int, epoch: int) -> Odometry:
        """This reading as the Odometry message the simulated base publishes for ``robot_id``."""
        return Odometry(
            seq=seq,
            stamp_ns=stamp_ns,
            robot_id=robot_id,
            epoch=epoch,
            x_m=self.x_m,
            y_m=self.y_m,
            theta_rad=self.theta_rad,
            v_mps=self.v_mps,
            omega_radps=self.omega_radps,
        )


_ZERO = Twist(u_mps=0.0, omega_radps=0.0)


class DiffDriveFirmware:
    """Velocity-command firmware of a differential-drive base (defaults: TurtleBot3 Burger)."""

    def __init__(
        self,
        *,
        wheel_radius_m: float = 0.033,
        wheel_separation_m: float = 0.160,
        wheel_max_radps: float = 6.67,
        u_max_mps: float = 0.22,
        omega_max_radps: float = 2.84,
        cmd_timeout_s: float = 0.5,
        ticks_per_rev: int | None = None,
    ) -> None:
        for name, value in (
            ("wheel_radius_m", wheel_radius_m),
            ("wheel_separation_m", wheel_separation_m),
            ("wheel_max_radps", wheel_max_radps),
            ("u_max_mps", u_max_mps),
            ("omega_max_radps", omega_max_radps),
            ("cmd_timeout_s", cmd_timeout_s),
        ):
            if not (math.isfinite(value) and value > 0.0):
                raise FirmwareError(
                    f"DiffDriveFirmware {name} must be finite and > 0, got {value!r}"
                )
        if ticks_per_rev is not None and ticks_per_rev <= 0:
            raise FirmwareError(f"DiffDriveFirmware ticks_per_rev must be > 0, got {ticks_per_rev}")
        self._r = wheel_radius_m
        self._track = wheel_separation_m
        self._wheel_max = wheel_max_radps
        self._u_max = u_max_mps
        self._omega_max = omega_max_radps
        self._timeout_s = cmd_timeout_s
        self._tick_rad = None if ticks_per_rev is None else 2.0 * math.pi / ticks_per_rev
        self._cmd = _ZERO
        self._cmd_stamp_s: float | None = None
        self._timed_out = False
        self._timeout_count = 0
        self._last_angles: tuple[float, float] | None = None
        self._odom = OdometryState(
            x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=0.0, omega_radps=0.0, stamp_s=0.0, distance_m=0.0
        )

    # -- commands -----------------------------------------------------------------------------

    def clip(self, u_mps: float, omega_radps: float) -> Twist:
        """The twist this base would actually drive for a request (ratio-preserving clipping)."""
        _check_finite("u_mps", u_mps)
        _check_finite("omega_radps", omega_radps)
        scale = 1.0
        if abs(u_mps) > self._u_max:
            scale = self._u_max / abs(u_mps)
        if abs(omega_radps) * scale > self._omega_max:
            scale = self._omega_max / abs(omega_radps)
        u, omega = u_mps * scale, omega_radps * scale
        left, right = self._wheels(u, omega)
        peak = max(abs(left), abs(right))
        if peak > self._wheel_max:
            wheel_scale = self._wheel_max / peak
            u, omega = u * wheel_scale, omega * wheel_scale
        return Twist(u_mps=u, omega_radps=omega)

    def command(self, u_mps: float, omega_radps: float, now_s: float) -> Twist:
        """Store a new velocity command (clipped) stamped `now_s`; returns the clipped twist."""
        _check_finite("now_s", now_s)
        self._cmd = self.clip(u_mps, omega_radps)
        self._cmd_stamp_s = now_s
        self._timed_out = False
        return self._cmd

    def wheel_targets(self, now_s: float) -> tuple[float, float]:
        """(left_radps, right_radps) for the motors; zero before the first command and once stale.

        A command is stale when more than `cmd_timeout_s` passed since it arrived; each transition
        into that state counts once in `timeout_count`, so the simulator can log it once.
        """
        _check_finite("now_s", now_s)
        if self._cmd_stamp_s is None:
            return (0.0, 0.0)
        if now_s - self._cmd_stamp_s > self._timeout_s:
            if not self._timed_out:
                self._timed_out = True
                self._timeout_count += 1
            return (0.0, 0.0)
        return self._wheels(self._cmd.u_mps, self._cmd.omega_radps)

    def sent_command(self) -> Twist:
        """The twist being applied: the last command after clipping, zero if none or timed out."""
        if self._cmd_stamp_s is None or self._timed_out:
            return _ZERO
        return self._cmd

    @property
    def timed_out(self) -> bool:
        """True once `wheel_targets()` found the last command stale, until the next command."""
        return self._timed_out

    @property
    def timeout_count(self) -> int:
        """How many times a command went stale (transitions, not calls)."""
        return self._timeout_count

    # -- odometry ----------------------------------------------------------------------------

    def reset_odometry(self, *, x_m: float = 0.0, y_m: float = 0.0, theta_rad: float = 0.0) -> None:
        """Restart dead reckoning at a pose; the next encoder reading becomes the reference."""
        for name, value in (("x_m", x_m), ("y_m", y_m), ("theta_rad", theta_rad)):
            _check_finite(name, value)
        self._last_angles = None
        self._odom = OdometryState(
            x_m=x_m,
            y_m=y_m,
            theta_rad=_wrap(theta_rad),
            v_mps=0.0,
            omega_radps=0.0,
            stamp_s=self._odom.stamp_s,
            distance_m=0.0,
        )

    def update_odometry(self, left_rad: float, right_rad: float, now_s: float) -> OdometryState:
        """Integrate encoder angles (unwrapped joint angles) read at `now_s`.

        Midpoint rule: the chord of each increment is taken at the mean heading of the interval,
        exact for a constant-curvature increment up to O(d_theta^2) in length. v and omega are
        the increments over the elapsed time; the first reading only sets the reference.
        """
        _check_finite("left_rad", left_rad)
        _check_finite("right_rad", right_rad)
        _check_finite("now_s", now_s)
        angles = (self._quantise(left_rad), self._quantise(right_rad))
        prev = self._last_angles
        odom = self._odom
        self._last_angles = angles
        if prev is None:
            self._odom = dataclasses.replace(odom, v_mps=0.0, omega_radps=0.0, stamp_s=now_s)
            return self._odom
        d_left = (angles[0] - prev[0]) * self._r
        d_right = (angles[1] - prev[1]) * self._r
        d_s = 0.5 * (d_left + d_right)
        d_theta = (d_right - d_left) / self._track
        heading_mid = odom.theta_rad + 0.5 * d_theta
        dt_s = now_s - odom.stamp_s
        if dt_s > 0.0:
            v, omega = d_s / dt_s, d_theta / dt_s
        else:  # same stamp twice: keep the last measured speeds rather than divide by zero
            v, omega = odom.v_mps, odom.omega_radps
        self._odom = OdometryState(
            x_m=odom.x_m + d_s * math.cos(heading_mid),
            y_m=odom.y_m + d_s * math.sin(heading_mid),
            theta_rad=_wrap(odom.theta_rad + d_theta),
            v_mps=v,
            omega_radps=omega,
            stamp_s=now_s,
            distance_m=odom.distance_m + abs(d_s),
        )
        return self._odom

    @property
    def odometry(self) -> OdometryState:
        return self._odom

    # -- helpers -----------------------------------------------------------------------------

    def _wheels(self, u_mps: float, omega_radps: float) -> tuple[float, float]:
        half = 0.5 * self._track * omega_radps
        return ((u_mps - half) / self._r, (u_mps + half) / self._r)

    def _quantise(self, angle_rad: float) -> float:
        if self._tick_rad is None:
            return angle_rad
        # An incremental encoder reports whole ticks; floor keeps the error in [0, 1 tick).
        return math.floor(angle_rad / self._tick_rad) * self._tick_rad


def _check_finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise FirmwareError(f"{name} must be finite, got {value!r}")


def _wrap(angle_rad: float) -> float:
    wrapped = math.remainder(angle_rad, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped
