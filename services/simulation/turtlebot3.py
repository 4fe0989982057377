"""A TurtleBot3 Burger built from pybullet primitives, with the real robot's figures.

Frame: the body frame sits at the midpoint of the wheel axle, at wheel-centre height, x forward,
y left. That is the unicycle reference point (the point with no lateral velocity), so `truth()` is
directly comparable with the kinematic model. The centre of mass sits behind and above it, as on the
real robot; pybullet reports the COM frame, which `read()` converts back to the body frame.

Wheels are sphere collision shapes on revolute joints: a sphere touches the ground at one point,
so the contact is clean and the robot tracks the commanded wheel speeds almost exactly. The real
Burger has one rear ball caster; this model adds a front one so it stays level under hard braking.
Both are frictionless spheres touching the ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pybullet as p

KIND = "turtlebot3"

_LEFT_WHEEL_LINK = 0
_RIGHT_WHEEL_LINK = 1
_FRONT_CASTER_LINK = 2
_REAR_CASTER_LINK = 3
_WHEEL_JOINTS = (_LEFT_WHEEL_LINK, _RIGHT_WHEEL_LINK)
_IDENTITY_QUAT = (0.0, 0.0, 0.0, 1.0)


class TurtleBot3Error(ValueError):
    """A bad TurtleBot3 spec, pose or wheel command, or a failed pybullet body creation."""


@dataclass(frozen=True, kw_only=True)
class TurtleBot3Spec:
    """Geometry, masses and actuator limits; defaults are the TurtleBot3 Burger's."""

    wheel_radius_m: float = 0.033
    wheel_separation_m: float = 0.160
    wheel_width_m: float = 0.018  # visual only: the collision shape is a sphere
    wheel_mass_kg: float = 0.09
    # 0.22 m/s / 0.033 m; an XL430-W250 Dynamixel stalls at about 1.5 N m.
    wheel_max_radps: float = 6.67
    wheel_max_torque_nm: float = 1.5
    # Ramp on the motor speed targets (a Dynamixel's profile acceleration): 100 rad/s^2 is
    # 3.3 m/s^2 at the rim. Accelerating shifts load onto the rear caster, so friction can only
    # push this robot at about 4 m/s^2; a faster spin-up slips both wheels, and two slipping
    # wheels push equally hard, so an arc would start straight and keep a heading error.
    wheel_max_accel_radps2: float = 100.0
    wheel_friction: float = 1.0
    chassis_mass_kg: float = 0.81
    chassis_length_m: float = 0.14
    chassis_width_m: float = 0.14
    height_m: float = 0.19
    ground_clearance_m: float = 0.010
    # Chassis centre relative to the axle midpoint (the Burger's axle is ahead of its centre).
    chassis_offset_x_m: float = -0.032
    com_offset_x_m: float = -0.032
    com_height_m: float = 0.06  # above the ground
    caster_radius_m: float = 0.008
    caster_mass_kg: float = 0.005
    front_caster_x_m: float = 0.030
    rear_caster_x_m: float = -0.081

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not math.isfinite(value):
                raise TurtleBot3Error(f"TurtleBot3Spec.{name} must be finite, got {value!r}")
        positive = (
            "wheel_radius_m",
            "wheel_separation_m",
            "wheel_width_m",
            "wheel_mass_kg",
            "wheel_max_radps",
            "wheel_max_torque_nm",
            "wheel_max_accel_radps2",
            "chassis_mass_kg",
            "chassis_length_m",
            "chassis_width_m",
            "height_m",
            "caster_radius_m",
            "caster_mass_kg",
        )
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise TurtleBot3Error(
                    f"TurtleBot3Spec.{name} must be > 0, got {getattr(self, name)}"
                )
        if not 0.0 <= self.ground_clearance_m < self.height_m:
            raise TurtleBot3Error(
                f"TurtleBot3Spec.ground_clearance_m must be in [0, height_m), "
                f"got {self.ground_clearance_m}"
            )
        if not self.caster_radius_m <= self.wheel_radius_m:
            raise TurtleBot3Error(
                f"TurtleBot3Spec.caster_radius_m must be <= wheel_radius_m, "
                f"got {self.caster_radius_m}"
            )
        if not self.rear_caster_x_m < self.com_offset_x_m < self.front_caster_x_m:
            raise TurtleBot3Error(
                "TurtleBot3Spec needs rear_caster_x_m < com_offset_x_m < front_caster_x_m, got "
                f"{self.rear_caster_x_m}, {self.com_offset_x_m}, {self.front_caster_x_m}"
            )
        if self.wheel_friction < 0.0:
            raise TurtleBot3Error(
                f"TurtleBot3Spec.wheel_friction must be >= 0, got {self.wheel_friction}"
            )

    @property
    def total_mass_kg(self) -> float:
        return self.chassis_mass_kg + 2.0 * self.wheel_mass_kg + 2.0 * self.caster_mass_kg


class TurtleBot3:
    """One simulated Burger in a pybullet client; implements the world's `Robot` protocol."""

    def __init__(
        self,
        robot_id: str,
        world_client: int,
        x_m: float = 0.0,
        y_m: float = 0.0,
        theta_rad: float = 0.0,
        *,
        spec: TurtleBot3Spec | None = None,
    ) -> None:
        if not robot_id:
            raise TurtleBot3Error("robot_id must be a non-empty string")
        if not all(math.isfinite(v) for v in (x_m, y_m, theta_rad)):
            raise TurtleBot3Error(
                f"robot {robot_id!r}: start pose must be finite, got ({x_m}, {y_m}, {theta_rad})"
            )
        self._robot_id = robot_id
        self._client = world_client
        self._spec = spec if spec is not None else TurtleBot3Spec()
        # COM relative to the body frame (body frame is at wheel-centre height).
        self._com_local = (
            self._spec.com_offset_x_m,
            0.0,
            self._spec.com_height_m - self._spec.wheel_radius_m,
        )
        self._body_id = self._build(x_m, y_m, theta_rad)
        self._targets_radps = (0.0, 0.0)
        self._motor_radps = (0.0, 0.0)  # ramped targets actually sent to the motors
        self._position_m = (x_m, y_m, self._spec.wheel_radius_m)
        self._orientation = _IDENTITY_QUAT
        self._linear_mps = (0.0, 0.0, 0.0)
        self._angular_radps = (0.0, 0.0, 0.0)
        self._wheel_angles_rad = (0.0, 0.0)
        self._wheel_rates_radps = (0.0, 0.0)
        self.read()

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
    def spec(self) -> TurtleBot3Spec:
        return self._spec

    def set_wheel_targets(self, left_radps: float, right_radps: float) -> None:
        """Set the wheel speed targets; each is saturated at the motor's speed limit."""
        if not (math.isfinite(left_radps) and math.isfinite(right_radps)):
            raise TurtleBot3Error(
                f"robot {self._robot_id!r}: wheel targets must be finite, "
                f"got ({left_radps}, {right_radps})"
            )
        limit = self._spec.wheel_max_radps
        self._targets_radps = (
            min(max(left_radps, -limit), limit),
            min(max(right_radps, -limit), limit),
        )

    def wheel_targets(self) -> tuple[float, float]:
        """The saturated (left_radps, right_radps) targets; the motors ramp toward them."""
        return self._targets_radps

    def apply(self, dt_s: float) -> None:
        self._motor_radps = _ramp(
            self._motor_radps, self._targets_radps, self._spec.wheel_max_accel_radps2 * dt_s
        )
        torque = self._spec.wheel_max_torque_nm
        p.setJointMotorControlArray(
            self._body_id,
            list(_WHEEL_JOINTS),
            p.VELOCITY_CONTROL,
            targetVelocities=list(self._motor_radps),
            forces=[torque, torque],
            physicsClientId=self._client,
        )

    def read(self) -> None:
        com_pos, orn = p.getBasePositionAndOrientation(self._body_id, physicsClientId=self._client)
        com_vel, ang_vel = p.getBaseVelocity(self._body_id, physicsClientId=self._client)
        offset = _rotate(orn, self._com_local)
        self._position_m = (
            com_pos[0] - offset[0],
            com_pos[1] - offset[1],
            com_pos[2] - offset[2],
        )
        # Velocity of the body-frame origin: v_com + w x (origin - com); origin - com = -offset.
        wx, wy, wz = ang_vel
        ox, oy, oz = (-offset[0], -offset[1], -offset[2])
        self._linear_mps = (
            com_vel[0] + wy * oz - wz * oy,
            com_vel[1] + wz * ox - wx * oz,
            com_vel[2] + wx * oy - wy * ox,
        )
        self._orientation = (orn[0], orn[1], orn[2], orn[3])
        self._angular_radps = (wx, wy, wz)
        states = p.getJointStates(self._body_id, list(_WHEEL_JOINTS), physicsClientId=self._client)
        self._wheel_angles_rad = (states[0][0], states[1][0])
        self._wheel_rates_radps = (states[0][1], states[1][1])

    def truth(self) -> tuple[float, float, float]:
        """Ground-truth (x_m, y_m, theta_rad) of the axle midpoint, theta in (-pi, pi]."""
        return (self._position_m[0], self._position_m[1], _yaw(self._orientation))

    def truth_twist(self) -> tuple[float, float]:
        """Ground-truth (v_mps along the heading, omega_radps about world z)."""
        theta = _yaw(self._orientation)
        v = self._linear_mps[0] * math.cos(theta) + self._linear_mps[1] * math.sin(theta)
        return (v, self._angular_radps[2])

    def truth_pose3d(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """Ground-truth body-frame position (m) and orientation quaternion (x, y, z, w)."""
        return (self._position_m, self._orientation)

    def wheel_angles(self) -> tuple[float, float]:
        """True joint positions (left_rad, right_rad), unwrapped: what the encoders count."""
        return self._wheel_angles_rad

    def wheel_rates(self) -> tuple[float, float]:
        """True joint speeds (left_radps, right_radps)."""
        return self._wheel_rates_radps

    def _build(self, x_m: float, y_m: float, theta_rad: float) -> int:
        s = self._spec
        cid = self._client
        r = s.wheel_radius_m
        chassis_half = (
            s.chassis_length_m / 2.0,
            s.chassis_width_m / 2.0,
            (s.height_m - s.ground_clearance_m) / 2.0,
        )
        # Body frame is at wheel-centre height; the chassis box spans clearance..height.
        chassis_pos = (s.chassis_offset_x_m, 0.0, s.ground_clearance_m + chassis_half[2] - r)
        chassis_col = p.createCollisionShape(
            p.GEOM_BOX,
            halfExtents=chassis_half,
            collisionFramePosition=chassis_pos,
            physicsClientId=cid,
        )
        chassis_vis = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=chassis_half,
            visualFramePosition=chassis_pos,
            rgbaColor=(0.25, 0.25, 0.28, 1.0),
            physicsClientId=cid,
        )
        wheel_col = p.createCollisionShape(p.GEOM_SPHERE, radius=r, physicsClientId=cid)
        wheel_vis = p.createVisualShape(
            p.GEOM_CYLINDER,
            radius=r,
            length=s.wheel_width_m,
            visualFrameOrientation=p.getQuaternionFromEuler((math.pi / 2.0, 0.0, 0.0)),
            rgbaColor=(0.1, 0.1, 0.1, 1.0),
            physicsClientId=cid,
        )
        caster_col = p.createCollisionShape(
            p.GEOM_SPHERE, radius=s.caster_radius_m, physicsClientId=cid
        )
        caster_vis = p.createVisualShape(
            p.GEOM_SPHERE,
            radius=s.caster_radius_m,
            rgbaColor=(0.7, 0.7, 0.7, 1.0),
            physicsClientId=cid,
        )
        half_track = s.wheel_separation_m / 2.0
        caster_z = s.caster_radius_m - r  # caster bottom on the ground, like the wheels
        body_id: int = p.createMultiBody(
            baseMass=s.chassis_mass_kg,
            baseCollisionShapeIndex=chassis_col,
            baseVisualShapeIndex=chassis_vis,
            basePosition=(x_m, y_m, r),
            baseOrientation=p.getQuaternionFromEuler((0.0, 0.0, theta_rad)),
            baseInertialFramePosition=self._com_local,
            baseInertialFrameOrientation=_IDENTITY_QUAT,
            linkMasses=[s.wheel_mass_kg, s.wheel_mass_kg, s.caster_mass_kg, s.caster_mass_kg],
            linkCollisionShapeIndices=[wheel_col, wheel_col, caster_col, caster_col],
            linkVisualShapeIndices=[wheel_vis, wheel_vis, caster_vis, caster_vis],
            linkPositions=[
                (0.0, half_track, 0.0),
                (0.0, -half_track, 0.0),
                (s.front_caster_x_m, 0.0, caster_z),
                (s.rear_caster_x_m, 0.0, caster_z),
            ],
            linkOrientations=[_IDENTITY_QUAT] * 4,
            linkInertialFramePositions=[(0.0, 0.0, 0.0)] * 4,
            linkInertialFrameOrientations=[_IDENTITY_QUAT] * 4,
            linkParentIndices=[0, 0, 0, 0],
            linkJointTypes=[p.JOINT_REVOLUTE, p.JOINT_REVOLUTE, p.JOINT_FIXED, p.JOINT_FIXED],
            linkJointAxis=[(0.0, 1.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, 1.0)],
            physicsClientId=cid,
        )
        if body_id < 0:
            raise TurtleBot3Error(f"robot {self._robot_id!r}: pybullet createMultiBody failed")
        # pybullet's default damping (0.04) would act as air drag on a 1 kg robot.
        p.changeDynamics(body_id, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)
        for link in _WHEEL_JOINTS:
            p.changeDynamics(
                body_id,
                link,
                lateralFriction=s.wheel_friction,
                rollingFriction=0.0,
                spinningFriction=0.0,
                physicsClientId=cid,
            )
        for link in (_FRONT_CASTER_LINK, _REAR_CASTER_LINK):
            p.changeDynamics(
                body_id,
                link,
                lateralFriction=0.0,
                rollingFriction=0.0,
                spinningFriction=0.0,
                physicsClientId=cid,
            )
        return body_id


def _rotate(
    q: tuple[float, float, float, float] | list[float], v: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Rotate v by the unit quaternion q = (x, y, z, w)."""
    qx, qy, qz, qw = q
    # v' = v + 2 w (u x v) + 2 u x (u x v), u = (qx, qy, qz)
    tx = 2.0 * (qy * v[2] - qz * v[1])
    ty = 2.0 * (qz * v[0] - qx * v[2])
    tz = 2.0 * (qx * v[1] - qy * v[0])
    return (
        v[0] + qw * tx + (qy * tz - qz * ty),
        v[1] + qw * ty + (qz * tx - qx * tz),
        v[2] + qw * tz + (qx * ty - qy * tx),
    )


def _ramp(
    current: tuple[float, float], target: tuple[float, float], max_change: float
) -> tuple[float, float]:
    """Move both wheel speeds toward target, the faster-changing one by at most max_change.

    Both wheels are scaled together so they arrive at the same time: starting from rest, the
    robot keeps the commanded curvature while it accelerates instead of driving straight first.
    """
    d_left, d_right = target[0] - current[0], target[1] - current[1]
    peak = max(abs(d_left), abs(d_right))
    if peak <= max_change:
        return target
    scale = max_change / peak
    return (current[0] + d_left * scale, current[1] + d_right * scale)


def _yaw(q: tuple[float, float, float, float]) -> float:
    qx, qy, qz, qw = q
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
