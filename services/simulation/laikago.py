"""A Laikago quadruped (pybullet_data's URDF) walking under motion_imitation's MPC trot controller.

The body implements the world's `Robot` protocol (`apply` / `read` / `truth`: the world owns the one
physics step) and the same high-level interface as a TurtleBot3: a twist command with the firmware's
clipping and 0.5 s dead-man timeout in, odometry out. mocap_sim's loop speaks that interface in
wheel coordinates (`set_wheel_targets`, `wheel_angles`), so the quadruped exposes a *virtual*
differential drive: wheel targets map exactly back to the twist (u = r (l + r') / 2,
w = r (r' - l) / b), and leg odometry (the trunk's velocity along its heading and its yaw rate, what
a legged state estimator gives) is integrated into virtual encoder angles, which
:class:`~services.simulation.firmware.DiffDriveFirmware` dead-reckons like any other base.

Ground truth is the trunk's base frame projected on the ground plane (x, y, yaw). The robot falls
when the trunk drops below ``fall_height_m`` or tilts past ``fall_tilt_rad``; the fall is latched,
the motors are cut (a fallen walking robot cannot get up by trotting), and mocap_sim reports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pybullet as p

from conga.control import Limits
from conga.kinds import LAIKAGO
from services.simulation.firmware import DiffDriveFirmware
from services.simulation.locomotion import (
    LocomotionConfig,
    LocomotionError,
    MpcLocomotion,
    start_height_m,
    urdf_name,
)

KIND = "laikago"


class LaikagoError(ValueError):
    """A bad Laikago spec, start pose or command, or a physics rate it cannot walk at."""


@dataclass(frozen=True, kw_only=True)
class LaikagoSpec:
    stand_s: float = 0.3
    """Physics time the robot stands (joint PD on the default pose) before the trot starts."""
    fall_height_m: float = 0.25
    """The trunk stands at ~0.42 m; below this it has fallen."""
    fall_tilt_rad: float = 0.8
    u_offset_mps: float = 0.035
    """Added to the forward speed the MPC is asked for: at 1 kHz / 100 Hz the trot runs a constant
    0.035 m/s slower than asked (-0.035 m/s at zero, 0.265 at 0.3), like a base's calibration."""
    max_accel_mps2: float = 1.0
    """Ramp on the commanded forward speed, as a walking robot's high-level interface has."""
    max_yaw_accel_radps2: float = 4.0
    virtual_wheel_radius_m: float = 0.1
    virtual_track_m: float = 0.3
    locomotion: LocomotionConfig = field(default_factory=LocomotionConfig)

    def __post_init__(self) -> None:
        if not math.isfinite(self.u_offset_mps):
            raise LaikagoError(f"LaikagoSpec.u_offset_mps must be finite, got {self.u_offset_mps}")
        for name in (
            "stand_s",
            "fall_height_m",
            "fall_tilt_rad",
            "max_accel_mps2",
            "max_yaw_accel_radps2",
            "virtual_wheel_radius_m",
            "virtual_track_m",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise LaikagoError(f"LaikagoSpec.{name} must be finite and > 0, got {value!r}")


def check_physics_rate(physics_hz: float, spec: LaikagoSpec | None = None) -> None:
    """Raise LaikagoError unless the controller's period is a whole number of physics steps."""
    period_s = (spec or LaikagoSpec()).locomotion.control_period_s
    steps = period_s * physics_hz
    if physics_hz < 400.0 or abs(steps - round(steps)) > 1e-6:
        raise LaikagoError(
            f"a laikago needs [run] physics_hz >= 400 and a multiple of its "
            f"{1.0 / period_s:.0f} Hz controller (1000, 500 or 400 work); got {physics_hz:g}"
        )


def firmware_for(spec: LaikagoSpec, limits: Limits = LAIKAGO.limits) -> DiffDriveFirmware:
    """The twist firmware of the virtual drive: clips to the Laikago limits, 0.5 s dead-man."""
    r, b = spec.virtual_wheel_radius_m, spec.virtual_track_m
    return DiffDriveFirmware(
        wheel_radius_m=r,
        wheel_separation_m=b,
        # The walking limits are a box in (u, w); keep the virtual wheel diamond outside it.
        wheel_max_radps=(limits.u_max_mps + 0.5 * b * limits.omega_max_radps) / r * 1.001,
        u_max_mps=limits.u_max_mps,
        omega_max_radps=limits.omega_max_radps,
        ticks_per_rev=None,
    )


class Laikago:
    """One simulated Laikago in a shared pybullet world; implements the world's `Robot` protocol."""

    def __init__(
        self,
        robot_id: str,
        world_client: int,
        x_m: float = 0.0,
        y_m: float = 0.0,
        theta_rad: float = 0.0,
        *,
        dt_s: float,
        spec: LaikagoSpec | None = None,
    ) -> None:
        if not robot_id:
            raise LaikagoError("robot_id must be a non-empty string")
        if not all(math.isfinite(v) for v in (x_m, y_m, theta_rad)):
            raise LaikagoError(
                f"robot {robot_id!r}: start pose must be finite, got ({x_m}, {y_m}, {theta_rad})"
            )
        self._spec = spec if spec is not None else LaikagoSpec()
        try:
            check_physics_rate(1.0 / dt_s, self._spec)
        except LaikagoError as exc:
            raise LaikagoError(f"robot {robot_id!r}: {exc}") from None
        self._robot_id = robot_id
        self._client = world_client
        self._dt_s = dt_s
        self._body_id: int = p.loadURDF(
            urdf_name(),
            (x_m, y_m, start_height_m()),
            p.getQuaternionFromEuler((0.0, 0.0, theta_rad)),
            physicsClientId=world_client,
        )
        if self._body_id < 0:
            raise LaikagoError(f"robot {robot_id!r}: pybullet could not load {urdf_name()}")
        # The URDF gives each toe 0.1 spinning friction; with pybullet's friction cone (the world
        # default, which motion_imitation turns off world-wide) that torsional grip pins the
        # stance feet and the trot cannot yaw (0.003 rad/s for 0.6 asked). A point foot has none.
        for toe in _toe_links(self._body_id, world_client):
            p.changeDynamics(self._body_id, toe, spinningFriction=0.0, physicsClientId=world_client)
        try:
            self._loco = MpcLocomotion(
                world_client, self._body_id, dt_s=dt_s, config=self._spec.locomotion
            )
        except LocomotionError as exc:
            raise LaikagoError(f"robot {robot_id!r}: {exc}") from None
        self._target = (0.0, 0.0)  # commanded twist (u, w)
        self._twist = (0.0, 0.0)  # ramped twist handed to the controller
        self._fallen = False
        self._fell_at_s: float | None = None
        self._position_m = (x_m, y_m, start_height_m())
        self._rpy = (0.0, 0.0, theta_rad)
        self._v_heading_mps = 0.0
        self._yaw_rate_radps = 0.0
        self._wheel_angles_rad = (0.0, 0.0)
        self.read_pose()

    # -- identity -------------------------------------------------------------------------------

    @property
    def robot_id(self) -> str:
        return self._robot_id

    @property
    def kind(self) -> str:
        return KIND

    @property
    def body_id(self) -> int:
        return self._body_id

    @property
    def spec(self) -> LaikagoSpec:
        return self._spec

    # -- state ----------------------------------------------------------------------------------

    @property
    def fallen(self) -> bool:
        """Latched once the trunk dropped or tilted past the spec's thresholds."""
        return self._fallen

    @property
    def fell_at_s(self) -> float | None:
        """The robot's physics time of the fall (None while standing)."""
        return self._fell_at_s

    @property
    def body_height_m(self) -> float:
        return self._position_m[2]

    @property
    def time_s(self) -> float:
        """Physics time this robot has been stepped for."""
        return self._loco.time_s

    def truth(self) -> tuple[float, float, float]:
        """Ground-truth (x_m, y_m, theta_rad) of the trunk, theta in (-pi, pi]."""
        return (self._position_m[0], self._position_m[1], self._rpy[2])

    def truth_twist(self) -> tuple[float, float]:
        """Ground-truth (v_mps along the heading, omega_radps about world z)."""
        return (self._v_heading_mps, self._yaw_rate_radps)

    # -- the virtual drive ------------------------------------------------------------------------

    def set_wheel_targets(self, left_radps: float, right_radps: float) -> None:
        """Virtual wheel speeds from the firmware; mapped exactly back to the body twist."""
        if not (math.isfinite(left_radps) and math.isfinite(right_radps)):
            raise LaikagoError(
                f"robot {self._robot_id!r}: wheel targets must be finite, "
                f"got ({left_radps}, {right_radps})"
            )
        r, b = self._spec.virtual_wheel_radius_m, self._spec.virtual_track_m
        self._target = (0.5 * r * (left_radps + right_radps), r * (right_radps - left_radps) / b)

    def wheel_angles(self) -> tuple[float, float]:
        """Virtual encoder angles (left_rad, right_rad) integrated from leg odometry."""
        return self._wheel_angles_rad

    # -- world protocol ---------------------------------------------------------------------------

    def apply(self, dt_s: float) -> None:
        if abs(dt_s - self._dt_s) > 1e-12:
            raise LaikagoError(
                f"robot {self._robot_id!r} was built for dt {self._dt_s} s, stepped with {dt_s} s"
            )
        if self._fallen:
            self._loco.apply()
            return
        if not self._loco.walking and self._loco.time_s >= self._spec.stand_s:
            self._loco.start()
        self._twist = (
            _toward(self._twist[0], self._target[0], self._spec.max_accel_mps2 * dt_s),
            _toward(self._twist[1], self._target[1], self._spec.max_yaw_accel_radps2 * dt_s),
        )
        self._loco.set_twist(self._twist[0] + self._spec.u_offset_mps, self._twist[1])
        self._loco.apply()

    def read(self) -> None:
        self._loco.read()
        self.read_pose()
        r, b = self._spec.virtual_wheel_radius_m, self._spec.virtual_track_m
        v, w = self._v_heading_mps, self._yaw_rate_radps
        left, right = self._wheel_angles_rad
        self._wheel_angles_rad = (
            left + (v - 0.5 * b * w) * self._dt_s / r,
            right + (v + 0.5 * b * w) * self._dt_s / r,
        )
        spec = self._spec
        roll, pitch, _ = self._rpy
        if not self._fallen and (
            self._position_m[2] < spec.fall_height_m
            or abs(roll) > spec.fall_tilt_rad
            or abs(pitch) > spec.fall_tilt_rad
        ):
            self._fallen = True
            self._fell_at_s = self._loco.time_s
            self._loco.stop_motors()

    def read_pose(self) -> None:
        """Refresh the cached trunk pose and planar twist from pybullet."""
        cid = self._client
        pos, orn = p.getBasePositionAndOrientation(self._body_id, physicsClientId=cid)
        vel, ang = p.getBaseVelocity(self._body_id, physicsClientId=cid)
        roll, pitch, yaw = p.getEulerFromQuaternion(orn, physicsClientId=cid)
        self._position_m = (pos[0], pos[1], pos[2])
        self._rpy = (roll, pitch, yaw)
        self._v_heading_mps = vel[0] * math.cos(yaw) + vel[1] * math.sin(yaw)
        self._yaw_rate_radps = ang[2]


def _toe_links(body_id: int, client: int) -> list[int]:
    links = []
    for j in range(p.getNumJoints(body_id, physicsClientId=client)):
        if p.getJointInfo(body_id, j, physicsClientId=client)[12].decode().startswith("toe"):
            links.append(j)
    if len(links) != 4:
        raise LaikagoError(f"expected 4 toe links in {urdf_name()}, found {len(links)}")
    return links


def _toward(current: float, target: float, max_change: float) -> float:
    return current + min(max(target - current, -max_change), max_change)
