"""A motion-capture system's bodies as the fleet's Frame: names to robots, its world to the
fleet's plane, lost bodies marked.

A mocap system reports rigid bodies by name, each a position and an orientation in its own world
(z up). :class:`Framer` makes one Frame of them: every robot of the fleet is in it (its body's
name from ``bodies``, default the robot id), its pose projected to the plane (x, y, and the yaw of
its orientation), rotated by ``rotation_rad`` and then shifted by ``offset_m``; a robot whose body
is missing, or not finite, is in the frame with ``valid`` false; bodies that are no robot's are
counted and ignored (a mocap system tracks other things too).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from conga.geometry import wrap
from conga.messages import BodyPose, Frame
from conga.ros2 import yaw_of

Quaternion = tuple[float, float, float, float]
"""(x, y, z, w)."""


@dataclass(frozen=True, kw_only=True)
class Body:
    """One rigid body as a mocap system reports it (its own world, metres)."""

    name: str
    x_m: float
    y_m: float
    z_m: float
    q: Quaternion


@dataclass
class Framer:
    robot_ids: Sequence[str]
    source: str
    epoch: int
    bodies: Mapping[str, str] = field(default_factory=dict)
    offset_m: tuple[float, float] = (0.0, 0.0)
    rotation_rad: float = 0.0
    unknown_bodies: int = 0
    invalid_bodies: int = 0
    _seq: int = 0

    def __post_init__(self) -> None:
        self._names = {self.bodies.get(rid, rid): rid for rid in self.robot_ids}
        if len(self._names) != len(self.robot_ids):
            raise ValueError(f"two robots share a body name: {dict(self.bodies)}")
        self._cos, self._sin = math.cos(self.rotation_rad), math.sin(self.rotation_rad)

    def to_plane(self, body: Body) -> tuple[float, float, float] | None:
        """The body's (x, y, heading) in the fleet's plane (None: not finite, or no rotation)."""
        values = (body.x_m, body.y_m, *body.q)
        norm = math.sqrt(sum(v * v for v in body.q))
        if not all(math.isfinite(v) for v in values) or norm < 1e-9:
            return None
        x = self._cos * body.x_m - self._sin * body.y_m + self.offset_m[0]
        y = self._sin * body.x_m + self._cos * body.y_m + self.offset_m[1]
        qx, qy, qz, qw = (v / norm for v in body.q)
        return x, y, wrap(yaw_of(qx, qy, qz, qw) + self.rotation_rad)

    def frame(
        self,
        bodies: Sequence[Body],
        *,
        stamp_ns: int,
        sent_ns: int,
        wall_ns: int,
        number: int | None = None,
    ) -> Frame:
        """One Frame of what the system reported (``number``: its frame number; default, this
        framer's own count)."""
        seen: dict[str, tuple[float, float, float]] = {}
        for body in bodies:
            rid = self._names.get(body.name)
            if rid is None:
                self.unknown_bodies += 1
                continue
            pose = self.to_plane(body)
            if pose is None:
                self.invalid_bodies += 1
                continue
            seen[rid] = pose
        out = tuple(
            BodyPose(rid, *seen[rid], True) if rid in seen else BodyPose(rid, 0.0, 0.0, 0.0, False)
            for rid in self.robot_ids
        )
        frame = Frame(
            seq=self._seq,
            stamp_ns=stamp_ns,
            source=self.source,
            epoch=self.epoch,
            frame=self._seq if number is None else number,
            sent_ns=max(sent_ns, stamp_ns),
            wall_ns=wall_ns,
            bodies=out,
        )
        self._seq += 1
        return frame
