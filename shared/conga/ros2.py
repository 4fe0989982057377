"""ROS 2 over Zenoh without a ROS 2 installation: the wire of rmw_zenoh and zenoh-bridge-ros2dds.

Messages, CDR and RIHS01 type hashes come from ``rosbags`` (pure Python, ships the Humble and
Jazzy message definitions); this module only adds what rmw_zenoh puts around them (pure: bytes and
strings in and out, no Zenoh):

* ``transport = "rmw_zenoh"`` (rmw_zenoh_cpp, Humble >= 0.1.2, Jazzy >= 0.2.4): data key
  ``<domain>/<topic, one leading and trailing '/' stripped>/<pkg>::msg::dds_::<Type>_/<hash>``,
  where the hash is the type's ``RIHS01_...`` on Jazzy and the literal ``TypeHashNotSupported`` on
  Humble (robot subscribers declare exactly this key); payload CDR little-endian with its 4-byte
  encapsulation header; a 33-byte attachment on every sample (int64 LE sequence number from 1,
  int64 LE source timestamp in ns, a length byte 16, the 16-byte publisher GID: rmw_zenoh drops a
  sample without it); liveliness tokens under ``@ros2_lv/`` for ``ros2 node list`` / ``ros2 topic
  list`` (names with every '/' written '%', the QoS of an rclcpp ``QoS(10)``).
* ``transport = "bridge"`` (zenoh-bridge-ros2dds): key ``<topic without its leading '/'>``, raw
  CDR, no attachment, no tokens.

A TurtleBot3 on Jazzy subscribes ``geometry_msgs/msg/TwistStamped`` on ``cmd_vel``
(``enable_stamped_cmd_vel``), on Humble ``geometry_msgs/msg/Twist``. Sources:
ros2/rmw_zenoh ``liveliness_utils.cpp``, ``attachment_helpers.cpp``, ``rmw_publisher_data.cpp``;
zenoh-plugin-ros2dds ``ros2_utils.rs``.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from functools import cache
from typing import Any, Literal

import numpy as np
import xxhash
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

Distro = Literal["humble", "jazzy"]
Transport = Literal["rmw_zenoh", "bridge"]
DISTROS: tuple[Distro, ...] = ("humble", "jazzy")
TRANSPORTS: tuple[Transport, ...] = ("rmw_zenoh", "bridge")

TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
NAMED_POSE = "motion_capture_tracking_interfaces/msg/NamedPose"
NAMED_POSE_ARRAY = "motion_capture_tracking_interfaces/msg/NamedPoseArray"
HUMBLE_HASH = "TypeHashNotSupported"
DEFAULT_QOS = "::,10:,:,:,,"
"""An rclcpp ``QoS(10)`` (reliable, volatile, keep last 10) as rmw_zenoh writes it in a token."""
ATTACHMENT_BYTES = 33
_ATTACHMENT = struct.Struct("<qqB16s")
_GID_BYTES = 16
# motion_capture_tracking's interfaces (IMRCLab/motion_capture_tracking, branch ros2): not in the
# standard stores, registered from their .msg text.
_CUSTOM = {
    NAMED_POSE: "string name\ngeometry_msgs/Pose pose\n",
    NAMED_POSE_ARRAY: "std_msgs/Header header\nNamedPose[] poses\n",
}


class Ros2Error(ValueError):
    """Bytes that are not the ROS 2 message (or attachment) expected, or a bad name."""


@cache
def typestore(distro: Distro) -> Typestore:
    """The rosbags typestore of a distro, with motion_capture_tracking's interfaces added."""
    if distro not in DISTROS:
        raise Ros2Error(f"distro must be one of {DISTROS}, got {distro!r}")
    store = get_typestore(Stores.ROS2_JAZZY if distro == "jazzy" else Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in _CUSTOM.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def cmd_vel_type(distro: Distro) -> str:
    """What a TurtleBot3 subscribes on ``cmd_vel``: TwistStamped on Jazzy, Twist on Humble."""
    return TWIST_STAMPED if distro == "jazzy" else TWIST


def dds_type(msgtype: str) -> str:
    """``geometry_msgs/msg/Twist`` -> ``geometry_msgs::msg::dds_::Twist_`` (rmw_zenoh's spelling)."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg" or not all(parts):
        raise Ros2Error(f"not a message type name: {msgtype!r}")
    return f"{parts[0]}::msg::dds_::{parts[2]}_"


@cache
def type_hash(distro: Distro, msgtype: str) -> str:
    """The type hash in rmw_zenoh's keys and tokens (Humble has none: a fixed literal)."""
    if distro == "humble":
        return HUMBLE_HASH
    return str(typestore(distro).hash_rihs01(msgtype))


def fq_topic(namespace: str, topic: str) -> str:
    """The fully qualified topic of ``topic`` in ``namespace`` (``/tb1`` + ``cmd_vel`` ->
    ``/tb1/cmd_vel``; an absolute topic stays as it is)."""
    if not topic or "//" in topic or "//" in namespace:
        raise Ros2Error(f"bad topic {topic!r} in namespace {namespace!r}")
    if topic.startswith("/"):
        return topic
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{ns}/{topic}"


def _strip(name: str) -> str:
    """rmw_zenoh's ``strip_slashes``: one leading and one trailing '/' removed, inner ones kept."""
    if name.startswith("/"):
        name = name[1:]
    if name.endswith("/"):
        name = name[:-1]
    return name


def mangle(name: str) -> str:
    """A name in a liveliness token: every '/' written '%' (the root namespace '/' is '%')."""
    return name.replace("/", "%")


@dataclass(frozen=True, kw_only=True)
class Wire:
    """How one robot's (or the localisation's) ROS 2 topics travel."""

    distro: Distro = "jazzy"
    transport: Transport = "rmw_zenoh"
    domain_id: int = 0

    def __post_init__(self) -> None:
        if self.distro not in DISTROS:
            raise Ros2Error(f"distro must be one of {DISTROS}, got {self.distro!r}")
        if self.transport not in TRANSPORTS:
            raise Ros2Error(f"transport must be one of {TRANSPORTS}, got {self.transport!r}")
        if not 0 <= self.domain_id <= 232:  # the DDS domain id range ROS 2 allows
            raise Ros2Error(f"domain_id must be in 0..232, got {self.domain_id}")

    def key(self, topic: str, msgtype: str) -> str:
        """The data key of ``topic`` (fully qualified) carrying ``msgtype``."""
        if self.transport == "bridge":
            return _strip(topic)
        return f"{self.domain_id}/{_strip(topic)}/{dds_type(msgtype)}/{type_hash(self.distro, msgtype)}"

    def key_any_hash(self, topic: str, msgtype: str) -> str:
        """A subscription key for ``topic`` that takes the type whatever its hash (a robot of
        either distro); the bridge's key has no type."""
        if self.transport == "bridge":
            return _strip(topic)
        return f"{self.domain_id}/{_strip(topic)}/{dds_type(msgtype)}/*"

    @property
    def attached(self) -> bool:
        """Whether samples carry rmw_zenoh's attachment (and entities their tokens)."""
        return self.transport == "rmw_zenoh"


# --- attachment and tokens (rmw_zenoh) ---------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Attachment:
    sequence: int
    source_timestamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        if len(self.gid) != _GID_BYTES:
            raise Ros2Error(f"a GID has {_GID_BYTES} bytes, got {len(self.gid)}")
        return _ATTACHMENT.pack(self.sequence, self.source_timestamp_ns, _GID_BYTES, self.gid)


def decode_attachment(data: bytes) -> Attachment:
    """rmw_zenoh's 33-byte attachment; Ros2Error for any other length or layout (the old keyed
    format of Humble <= 0.1.1 / Jazzy <= 0.2.3 included)."""
    if len(data) != ATTACHMENT_BYTES:
        raise Ros2Error(f"attachment of {len(data)} bytes, expected {ATTACHMENT_BYTES}")
    seq, stamp, length, gid = _ATTACHMENT.unpack(data)
    if length != _GID_BYTES:
        raise Ros2Error(f"attachment GID length byte {length}, expected {_GID_BYTES}")
    return Attachment(sequence=seq, source_timestamp_ns=stamp, gid=gid)


def gid_for(token: str) -> bytes:
    """A publisher's GID as rmw_zenoh makes it: XXH3-128 of its liveliness token, low 64 bits
    then high 64 bits, each little-endian."""
    return xxhash.xxh3_128(token.encode()).digest()[::-1]


def node_token(*, domain_id: int, zid: str, node_id: int, namespace: str, node: str) -> str:
    """The liveliness token of a node (``ros2 node list`` shows it)."""
    ns = mangle(namespace if namespace else "/")
    return f"@ros2_lv/{domain_id}/{zid}/{node_id}/{node_id}/NN/%/{ns}/{node}"


def endpoint_token(
    *,
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: Literal["MP", "MS"],
    namespace: str,
    node: str,
    topic: str,
    msgtype: str,
    distro: Distro,
    qos: str = DEFAULT_QOS,
) -> str:
    """The liveliness token of a publisher (MP) or subscription (MS) of ``topic`` (fully
    qualified; ``ros2 topic list`` shows it)."""
    ns = mangle(namespace if namespace else "/")
    return (
        f"@ros2_lv/{domain_id}/{zid}/{node_id}/{entity_id}/{kind}/%/{ns}/{node}/"
        f"{mangle(topic)}/{dds_type(msgtype)}/{type_hash(distro, msgtype)}/{qos}"
    )


# --- messages ------------------------------------------------------------------------------------


def _stamp(stamp_ns: int) -> tuple[int, int]:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nanosec


def _check(*values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise Ros2Error(f"non-finite values in a message: {values}")


def yaw_of(qx: float, qy: float, qz: float, qw: float) -> float:
    """The heading (rotation about z) of a unit quaternion."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def quaternion_of(yaw_rad: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw_rad`` about z."""
    return 0.0, 0.0, math.sin(0.5 * yaw_rad), math.cos(0.5 * yaw_rad)


def encode_cmd_vel(
    distro: Distro, u_mps: float, omega_radps: float, *, stamp_ns: int, frame_id: str = ""
) -> bytes:
    """A body twist as the ``cmd_vel`` message of ``distro`` (CDR with its header)."""
    _check(u_mps, omega_radps)
    ts = typestore(distro)
    t = ts.types
    vec = t["geometry_msgs/msg/Vector3"]
    twist = t[TWIST](
        linear=vec(x=float(u_mps), y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=float(omega_radps))
    )
    if cmd_vel_type(distro) == TWIST:
        return bytes(ts.serialize_cdr(twist, TWIST))
    sec, nanosec = _stamp(stamp_ns)
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )
    return bytes(ts.serialize_cdr(t[TWIST_STAMPED](header=header, twist=twist), TWIST_STAMPED))


@dataclass(frozen=True, kw_only=True)
class Twist2D:
    stamp_ns: int
    """The header stamp (0 for an unstamped Twist)."""
    u_mps: float
    omega_radps: float


def _deserialize(distro: Distro, data: bytes, msgtype: str) -> Any:
    if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
        raise Ros2Error(f"not CDR (encapsulation header {data[:4].hex()!r})")
    try:
        return typestore(distro).deserialize_cdr(bytes(data), msgtype)
    except Exception as exc:  # rosbags raises assorted errors (struct, index, unicode) on garbage
        raise Ros2Error(f"bad {msgtype}: {type(exc).__name__}: {exc}") from None


def decode_cmd_vel(distro: Distro, data: bytes) -> Twist2D:
    """The body twist of a ``cmd_vel`` message of ``distro`` (what a robot would act on)."""
    if cmd_vel_type(distro) == TWIST:
        msg = _deserialize(distro, data, TWIST)
        stamp_ns, twist = 0, msg
    else:
        msg = _deserialize(distro, data, TWIST_STAMPED)
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        twist = msg.twist
    _check(twist.linear.x, twist.angular.z)
    return Twist2D(
        stamp_ns=stamp_ns, u_mps=float(twist.linear.x), omega_radps=float(twist.angular.z)
    )


@dataclass(frozen=True, kw_only=True)
class Odom2D:
    """A nav_msgs/Odometry reduced to the plane."""

    stamp_ns: int
    frame_id: str
    child_frame_id: str
    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float
    omega_radps: float


def decode_odometry(distro: Distro, data: bytes) -> Odom2D:
    msg = _deserialize(distro, data, ODOMETRY)
    p, q, tw = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
    _check(p.x, p.y, q.x, q.y, q.z, q.w, tw.linear.x, tw.angular.z)
    return Odom2D(
        stamp_ns=msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec,
        frame_id=str(msg.header.frame_id),
        child_frame_id=str(msg.child_frame_id),
        x_m=float(p.x),
        y_m=float(p.y),
        theta_rad=yaw_of(q.x, q.y, q.z, q.w),
        v_mps=float(tw.linear.x),
        omega_radps=float(tw.angular.z),
    )


def encode_odometry(distro: Distro, odom: Odom2D) -> bytes:
    """A planar odometry reading as nav_msgs/Odometry (zero covariances): what a TurtleBot3
    publishes on ``odom``."""
    ts = typestore(distro)
    t = ts.types
    sec, nanosec = _stamp(odom.stamp_ns)
    qx, qy, qz, qw = quaternion_of(odom.theta_rad)
    vec = t["geometry_msgs/msg/Vector3"]
    msg = t[ODOMETRY](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=odom.frame_id
        ),
        child_frame_id=odom.child_frame_id,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](
            pose=_pose(t, odom.x_m, odom.y_m, 0.0, (qx, qy, qz, qw)),
            covariance=np.zeros(36, dtype=np.float64),
        ),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t[TWIST](
                linear=vec(x=odom.v_mps, y=0.0, z=0.0),
                angular=vec(x=0.0, y=0.0, z=odom.omega_radps),
            ),
            covariance=np.zeros(36, dtype=np.float64),
        ),
    )
    return bytes(ts.serialize_cdr(msg, ODOMETRY))


def _pose(t: Any, x: float, y: float, z: float, q: tuple[float, float, float, float]) -> Any:
    return t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z)),
        orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
    )


@dataclass(frozen=True, kw_only=True)
class NamedPose:
    """One tracked body: its name, position and orientation (x, y, z, w) in the mocap's world."""

    name: str
    x_m: float
    y_m: float
    z_m: float
    q: tuple[float, float, float, float]


@dataclass(frozen=True, kw_only=True)
class PoseArray:
    stamp_ns: int
    frame_id: str
    poses: tuple[NamedPose, ...]


def _named(name: str, pose: Any) -> NamedPose:
    p, o = pose.position, pose.orientation
    _check(p.x, p.y, p.z, o.x, o.y, o.z, o.w)
    return NamedPose(
        name=str(name), x_m=float(p.x), y_m=float(p.y), z_m=float(p.z), q=(o.x, o.y, o.z, o.w)
    )


def decode_named_pose_array(distro: Distro, data: bytes) -> PoseArray:
    msg = _deserialize(distro, data, NAMED_POSE_ARRAY)
    return PoseArray(
        stamp_ns=msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec,
        frame_id=str(msg.header.frame_id),
        poses=tuple(_named(p.name, p.pose) for p in msg.poses),
    )


def encode_named_pose_array(distro: Distro, array: PoseArray) -> bytes:
    ts = typestore(distro)
    t = ts.types
    sec, nanosec = _stamp(array.stamp_ns)
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=array.frame_id
    )
    poses = [
        t[NAMED_POSE](name=p.name, pose=_pose(t, p.x_m, p.y_m, p.z_m, p.q)) for p in array.poses
    ]
    return bytes(
        ts.serialize_cdr(t[NAMED_POSE_ARRAY](header=header, poses=poses), NAMED_POSE_ARRAY)
    )


def decode_pose_stamped(distro: Distro, data: bytes, name: str) -> PoseArray:
    """A geometry_msgs/PoseStamped (vrpn / mocap4r2 style, one topic per body) as a one-body
    array named ``name``."""
    msg = _deserialize(distro, data, POSE_STAMPED)
    return PoseArray(
        stamp_ns=msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec,
        frame_id=str(msg.header.frame_id),
        poses=(_named(name, msg.pose),),
    )


def encode_pose_stamped(distro: Distro, stamp_ns: int, frame_id: str, pose: NamedPose) -> bytes:
    ts = typestore(distro)
    t = ts.types
    sec, nanosec = _stamp(stamp_ns)
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )
    msg = t[POSE_STAMPED](header=header, pose=_pose(t, pose.x_m, pose.y_m, pose.z_m, pose.q))
    return bytes(ts.serialize_cdr(msg, POSE_STAMPED))
