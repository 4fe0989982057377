"""The ROS 2 wire (conga.ros2): bytes checked against an independent CDR encoder (pycdr2, the IDL
part of cyclonedds-python) and frozen hex vectors, hashes against the published RIHS01 values,
keys, attachments and liveliness tokens against rmw_zenoh's source.

No ``from __future__ import annotations`` here: pycdr2 reads the struct annotations at runtime."""

import contextlib
import math
import struct
from dataclasses import dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pycdr2 import IdlStruct
from pycdr2.types import array, float64, int32, sequence, uint32

from conga import ros2

# --- an independent encoder ---------------------------------------------------------------------


@dataclass
class Time(IdlStruct, typename="builtin_interfaces/msg/Time"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs/msg/Header"):
    stamp: Time
    frame_id: str


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs/msg/Vector3"):
    x: float64
    y: float64
    z: float64


@dataclass
class Twist(IdlStruct, typename="geometry_msgs/msg/Twist"):
    linear: Vector3
    angular: Vector3


@dataclass
class TwistStamped(IdlStruct, typename="geometry_msgs/msg/TwistStamped"):
    header: Header
    twist: Twist


@dataclass
class Point(IdlStruct, typename="geometry_msgs/msg/Point"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs/msg/Quaternion"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs/msg/Pose"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs/msg/PoseStamped"):
    header: Header
    pose: Pose


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs/msg/PoseWithCovariance"):
    pose: Pose
    covariance: array[float64, 36]  # type: ignore[valid-type]


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs/msg/TwistWithCovariance"):
    twist: Twist
    covariance: array[float64, 36]  # type: ignore[valid-type]


@dataclass
class Odometry(IdlStruct, typename="nav_msgs/msg/Odometry"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


@dataclass
class NamedPose(IdlStruct, typename="motion_capture_tracking_interfaces/msg/NamedPose"):
    name: str
    pose: Pose


@dataclass
class NamedPoseArray(IdlStruct, typename="motion_capture_tracking_interfaces/msg/NamedPoseArray"):
    header: Header
    poses: sequence[NamedPose]  # type: ignore[valid-type]


DISTROS = ("humble", "jazzy")

# Frozen vectors (rmw_zenoh / Fast-CDR little-endian, 4-byte encapsulation header 00 01 00 00).
TWIST_HEX = (
    "00010000" "9a9999999999b93f" "0000000000000000" "0000000000000000"
    "0000000000000000" "0000000000000000" "000000000000e03f"
)  # fmt: skip
TWIST_STAMPED_HEX = (
    "00010000" "01000000" "02000000" "01000000" "00000000"
    "9a9999999999b93f" "0000000000000000" "0000000000000000"
    "0000000000000000" "0000000000000000" "000000000000e03f"
)  # fmt: skip
NAMED_POSE_ARRAY_HEX = (
    "00010000010000000200000006000000776f726c64000000010000000400000063663100000000000000f03f"
    "00000000000000400000000000000840000000000000000000000000000000000000000000000000000000"
    "000000f03f"
)
POSE_STAMPED_HEX = (
    "000100000100000002000000040000006d617000000000000000f03f000000000000004000000000000008"
    "40000000000000000000000000000000000000000000000000000000000000f03f"
)


def _pose(x: float, y: float, z: float, q: tuple[float, float, float, float]) -> Pose:
    return Pose(position=Point(x=x, y=y, z=z), orientation=Quaternion(*q))


@pytest.mark.parametrize("distro", DISTROS)
def test_cmd_vel_bytes_match_the_standard(distro: ros2.Distro) -> None:
    data = ros2.encode_cmd_vel(distro, 0.1, 0.5, stamp_ns=1_000_000_002)
    if distro == "humble":
        want = Twist(linear=Vector3(0.1, 0.0, 0.0), angular=Vector3(0.0, 0.0, 0.5))
        assert data.hex() == TWIST_HEX
    else:
        twist = Twist(linear=Vector3(0.1, 0.0, 0.0), angular=Vector3(0.0, 0.0, 0.5))
        want = TwistStamped(header=Header(stamp=Time(1, 2), frame_id=""), twist=twist)
        assert data.hex() == TWIST_STAMPED_HEX
    assert data == want.serialize()  # pycdr2 adds the same encapsulation header
    back = ros2.decode_cmd_vel(distro, data)
    assert (back.u_mps, back.omega_radps) == (0.1, 0.5)
    assert back.stamp_ns == (0 if distro == "humble" else 1_000_000_002)


@pytest.mark.parametrize("distro", DISTROS)
def test_odometry_bytes_match_pycdr2_both_ways(distro: ros2.Distro) -> None:
    odom = ros2.Odom2D(stamp_ns=7_000_000_009, frame_id="odom", child_frame_id="base_footprint",
                       x_m=1.25, y_m=-0.5, theta_rad=0.75, v_mps=0.18, omega_radps=-0.3)  # fmt: skip
    data = ros2.encode_odometry(distro, odom)
    q = ros2.quaternion_of(0.75)
    want = Odometry(
        header=Header(stamp=Time(7, 9), frame_id="odom"),
        child_frame_id="base_footprint",
        pose=PoseWithCovariance(pose=_pose(1.25, -0.5, 0.0, q), covariance=[0.0] * 36),
        twist=TwistWithCovariance(
            twist=Twist(linear=Vector3(0.18, 0.0, 0.0), angular=Vector3(0.0, 0.0, -0.3)),
            covariance=[0.0] * 36,
        ),
    )
    assert data == want.serialize()
    back = ros2.decode_odometry(distro, want.serialize())
    assert back.stamp_ns == 7_000_000_009 and back.child_frame_id == "base_footprint"
    assert (back.x_m, back.y_m, back.v_mps, back.omega_radps) == (1.25, -0.5, 0.18, -0.3)
    assert back.theta_rad == pytest.approx(0.75, abs=1e-12)


@pytest.mark.parametrize("distro", DISTROS)
def test_named_pose_array_and_pose_stamped_bytes(distro: ros2.Distro) -> None:
    q = (0.0, 0.0, 0.0, 1.0)
    array_msg = ros2.PoseArray(
        stamp_ns=1_000_000_002,
        frame_id="world",
        poses=(ros2.NamedPose(name="cf1", x_m=1.0, y_m=2.0, z_m=3.0, q=q),),
    )
    data = ros2.encode_named_pose_array(distro, array_msg)
    assert data.hex() == NAMED_POSE_ARRAY_HEX
    want = NamedPoseArray(
        header=Header(stamp=Time(1, 2), frame_id="world"),
        poses=[NamedPose(name="cf1", pose=_pose(1.0, 2.0, 3.0, q))],
    )
    assert data == want.serialize()
    assert ros2.decode_named_pose_array(distro, want.serialize()) == array_msg
    stamped = ros2.encode_pose_stamped(distro, 1_000_000_002, "map", array_msg.poses[0])
    assert stamped.hex() == POSE_STAMPED_HEX
    assert (
        stamped
        == PoseStamped(header=Header(Time(1, 2), "map"), pose=_pose(1.0, 2.0, 3.0, q)).serialize()
    )
    one = ros2.decode_pose_stamped(distro, stamped, "tb1")
    assert one.poses[0].name == "tb1" and one.poses[0].x_m == 1.0 and one.frame_id == "map"


def test_type_hashes() -> None:
    # The published std_msgs/msg/String hash (rosidl, REP 2011).
    assert (
        ros2.typestore("jazzy").hash_rihs01("std_msgs/msg/String")
        == "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    )
    assert ros2.type_hash("jazzy", ros2.TWIST_STAMPED) == (
        "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
    )
    assert ros2.type_hash("jazzy", ros2.TWIST) == (
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
    )
    assert ros2.type_hash("jazzy", ros2.ODOMETRY) == (
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
    )
    assert ros2.type_hash("jazzy", ros2.POSE_STAMPED) == (
        "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
    )
    assert ros2.type_hash("humble", ros2.TWIST) == "TypeHashNotSupported"


def test_keys_both_transports() -> None:
    jazzy = ros2.Wire(distro="jazzy", transport="rmw_zenoh", domain_id=0)
    humble = ros2.Wire(distro="humble", transport="rmw_zenoh", domain_id=7)
    bridge = ros2.Wire(distro="jazzy", transport="bridge")
    topic = ros2.fq_topic("/tb1", "cmd_vel")
    assert topic == "/tb1/cmd_vel" and ros2.fq_topic("/", "poses") == "/poses"
    assert ros2.fq_topic("tb1/", "/poses") == "/poses"  # absolute names stay
    assert jazzy.key(topic, ros2.TWIST_STAMPED) == (
        "0/tb1/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/"
        "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
    )
    assert humble.key(topic, ros2.TWIST) == (
        "7/tb1/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"
    )
    assert jazzy.key_any_hash("/tb1/odom", ros2.ODOMETRY) == (
        "0/tb1/odom/nav_msgs::msg::dds_::Odometry_/*"
    )
    assert bridge.key(topic, ros2.TWIST_STAMPED) == "tb1/cmd_vel"
    assert bridge.key_any_hash("/poses", ros2.NAMED_POSE_ARRAY) == "poses"
    assert not bridge.attached and jazzy.attached
    assert (
        ros2.cmd_vel_type("jazzy") == ros2.TWIST_STAMPED
        and ros2.cmd_vel_type("humble") == ros2.TWIST
    )
    for bad in ({"distro": "iron"}, {"transport": "dds"}, {"domain_id": 233}):
        with pytest.raises(ros2.Ros2Error):
            ros2.Wire(**bad)  # type: ignore[arg-type]
    with pytest.raises(ros2.Ros2Error):
        ros2.dds_type("geometry_msgs/Twist")


def test_attachment_layout() -> None:
    gid = bytes(range(16))
    att = ros2.Attachment(sequence=1, source_timestamp_ns=1_700_000_000_123_456_789, gid=gid)
    data = att.encode()
    assert len(data) == 33
    assert data.hex() == "010000000000000015cd853dfe9c971710" + gid.hex()
    assert ros2.decode_attachment(data) == att
    assert data == struct.pack("<qq", 1, 1_700_000_000_123_456_789) + b"\x10" + gid
    for bad in (b"", data[:-1], data + b"\x00", data[:16] + b"\x0f" + gid):
        with pytest.raises(ros2.Ros2Error):
            ros2.decode_attachment(bad)
    with pytest.raises(ros2.Ros2Error):
        ros2.Attachment(sequence=1, source_timestamp_ns=0, gid=b"short").encode()


def test_liveliness_tokens_and_gid() -> None:
    zid = "3f0a764201b6d04414cb8b4d48a71bcc"
    node = ros2.node_token(
        domain_id=0, zid=zid, node_id=0, namespace="/tb1", node="conga_agent_tb1"
    )
    assert node == f"@ros2_lv/0/{zid}/0/0/NN/%/%tb1/conga_agent_tb1"
    pub = ros2.endpoint_token(domain_id=0, zid=zid, node_id=0, entity_id=1, kind="MP",
                              namespace="/tb1", node="conga_agent_tb1", topic="/tb1/cmd_vel",
                              msgtype=ros2.TWIST_STAMPED, distro="jazzy")  # fmt: skip
    assert pub == (
        f"@ros2_lv/0/{zid}/0/1/MP/%/%tb1/conga_agent_tb1/%tb1%cmd_vel/"
        "geometry_msgs::msg::dds_::TwistStamped_/"
        "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64/::,10:,:,:,,"
    )
    assert ros2.gid_for(pub).hex() == "48fa4404388393d211287974bf8f80cd"
    # rmw_zenoh's design.md example, whose GID an upstream build computes as below.
    example = (
        "@ros2_lv/0/abcdef0123456789abcdef0123456789/0/10/MP/%/%/talker/%chatter/"
        "std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
    )
    assert ros2.gid_for(example).hex() == "5d93eb0aa1fed6741fd0751922ffa030"
    assert ros2.node_token(domain_id=0, zid=zid, node_id=3, namespace="", node="n").endswith(
        "/3/3/NN/%/%/n"
    )


@pytest.mark.parametrize(
    ("decoder", "args"),
    [
        (ros2.decode_cmd_vel, ()),
        (ros2.decode_odometry, ()),
        (ros2.decode_named_pose_array, ()),
    ],
)
@pytest.mark.parametrize("data", [b"", b"\x00", b"\x00\x01\x00\x00", b"\xff" * 80, bytes(3)])
def test_bad_cdr_is_a_ros2_error(decoder: object, args: tuple[object, ...], data: bytes) -> None:
    with pytest.raises(ros2.Ros2Error):
        decoder("jazzy", data, *args)  # type: ignore[operator]


def test_nan_is_a_ros2_error() -> None:
    nan_twist = Twist(linear=Vector3(math.nan, 0.0, 0.0), angular=Vector3(0.0, 0.0, 0.0))
    with pytest.raises(ros2.Ros2Error):
        ros2.decode_cmd_vel("humble", nan_twist.serialize())
    with pytest.raises(ros2.Ros2Error):
        ros2.encode_cmd_vel("jazzy", math.inf, 0.0, stamp_ns=0)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.sampled_from(DISTROS))
def test_any_bytes_decode_or_raise_ros2_error(data: bytes, distro: ros2.Distro) -> None:
    for decode in (ros2.decode_cmd_vel, ros2.decode_odometry, ros2.decode_named_pose_array):
        with contextlib.suppress(ros2.Ros2Error):
            decode(distro, data)


@settings(max_examples=100, deadline=None)
@given(
    st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-math.pi, math.pi),
    st.integers(0, 2**40),
)  # fmt: skip
def test_odometry_round_trip(x: float, y: float, yaw: float, stamp: int) -> None:
    odom = ros2.Odom2D(stamp_ns=stamp, frame_id="odom", child_frame_id="base_link", x_m=x,
                       y_m=y, theta_rad=yaw, v_mps=0.1, omega_radps=0.2)  # fmt: skip
    back = ros2.decode_odometry("jazzy", ros2.encode_odometry("jazzy", odom))
    assert (back.x_m, back.y_m, back.stamp_ns) == (x, y, stamp)
    assert math.remainder(back.theta_rad - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
