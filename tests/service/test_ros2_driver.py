"""The ros2 driver and the localisation bridge against strict fakes, over real Zenoh on loopback.

The fake robot behaves as rmw_zenoh_cpp does: it subscribes only the exact hashed cmd_vel key,
drops (and counts) every sample without a valid 33-byte attachment, and publishes its odometry as
nav_msgs/Odometry with an attachment. The localisation bridge is fed by the ``mock`` backend of
``motioncapture`` and by a fake ROS 2 mocap node.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from conga import keys, ros2
from conga.control import ZERO, Command
from conga.kinds import TURTLEBOT3
from conga.messages import Frame, Status
from conga.scenario import parse
from services.common.mailbox import RateLimitedLog
from services.common.zenoh_config import BusConfig, endpoint, free_ports, open_session
from services.localisation.loop import LocalisationLoop
from services.robot_agent.drivers import NO_FRAME, DriverSettings, Ros2Settings
from services.robot_agent.drivers.ros2 import Ros2Driver
from services.telemetry import Telemetry

LOG = logging.getLogger("test_ros2_driver")


def wait_for(pred: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


@contextmanager
def two_sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    a, b = free_ports(2)
    with (
        open_session(BusConfig(listen=(endpoint(a),))) as robot,
        open_session(BusConfig(listen=(endpoint(b),), connect=(endpoint(a),))) as fleet,
    ):
        time.sleep(0.3)  # let the link and declarations settle
        yield robot, fleet


@dataclass
class FakeRobot:
    """rmw_zenoh's subscription semantics for one robot's cmd_vel, and its odometry publisher."""

    wire: ros2.Wire
    namespace: str
    received: list[tuple[ros2.Twist2D, ros2.Attachment | None]] = field(default_factory=list)
    dropped: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def declare(self, s: zenoh.Session) -> list[object]:
        topic = ros2.fq_topic(self.namespace, "cmd_vel")
        key = self.wire.key(topic, ros2.cmd_vel_type(self.wire.distro))
        self.odom_pub = s.declare_publisher(
            self.wire.key(ros2.fq_topic(self.namespace, "odom"), ros2.ODOMETRY)
        )
        return [s.declare_subscriber(key, self.on_cmd)]

    def on_cmd(self, sample: zenoh.Sample) -> None:
        att = None
        if self.wire.attached:
            try:
                if sample.attachment is None:
                    raise ros2.Ros2Error("no attachment")
                att = ros2.decode_attachment(sample.attachment.to_bytes())
            except ros2.Ros2Error:
                with self.lock:
                    self.dropped += 1
                return
        twist = ros2.decode_cmd_vel(self.wire.distro, sample.payload.to_bytes())
        with self.lock:
            self.received.append((twist, att))

    def odom(self, seq: int, stamp_ns: int, x: float, *, attach: bool = True) -> None:
        data = ros2.encode_odometry(
            self.wire.distro,
            ros2.Odom2D(stamp_ns=stamp_ns, frame_id="odom", child_frame_id="base_footprint",
                        x_m=x, y_m=0.5, theta_rad=0.25, v_mps=0.1, omega_radps=0.0),
        )  # fmt: skip
        if self.wire.attached and attach:
            att = ros2.Attachment(sequence=seq, source_timestamp_ns=stamp_ns, gid=bytes(16))
            self.odom_pub.put(data, attachment=att.encode())
        else:
            self.odom_pub.put(data)


def _driver(s: zenoh.Session, wire: ros2.Wire, problems: RateLimitedLog) -> Ros2Driver:
    settings = DriverSettings(
        fleet="default",
        robot_id="tb1",
        limits=TURTLEBOT3.limits,
        ros2=Ros2Settings(wire=wire, namespace="/tb1"),
    )
    return Ros2Driver(s, settings, problems)


WIRES = [
    ros2.Wire(distro="jazzy", transport="rmw_zenoh"),
    ros2.Wire(distro="humble", transport="rmw_zenoh", domain_id=3),
    ros2.Wire(distro="jazzy", transport="bridge"),
    ros2.Wire(distro="humble", transport="bridge"),
]


@pytest.mark.parametrize("wire", WIRES, ids=lambda w: f"{w.distro}-{w.transport}")
def test_commands_reach_a_strict_robot(wire: ros2.Wire) -> None:
    robot = FakeRobot(wire=wire, namespace="/tb1")
    with two_sessions() as (rs, fs):
        declared = robot.declare(rs)
        problems = RateLimitedLog(LOG)
        driver = _driver(fs, wire, problems)
        try:
            time.sleep(0.3)
            sent = [driver.send(Command(u_mps=0.1 * i, omega_radps=0.5), status=Status.TRACKING,
                                tag=NO_FRAME) for i in range(1, 4)]  # fmt: skip
            clipped = driver.send(
                Command(u_mps=5.0, omega_radps=0.0), status=Status.TRACKING, tag=NO_FRAME
            )
            driver.send(ZERO, status=Status.STOPPED, tag=NO_FRAME)
            assert wait_for(lambda: len(robot.received) == 5)
        finally:
            driver.close()
            for d in declared:
                d.undeclare()  # type: ignore[attr-defined]
    assert robot.dropped == 0
    twists = [t for t, _ in robot.received]
    assert [round(t.u_mps, 9) for t in twists[:3]] == [round(c.u_mps, 9) for c in sent]
    assert clipped.u_mps == pytest.approx(TURTLEBOT3.limits.u_max_mps)
    assert twists[3].u_mps == pytest.approx(TURTLEBOT3.limits.u_max_mps)
    assert (twists[4].u_mps, twists[4].omega_radps) == (0.0, 0.0)  # the stop reached the robot
    if wire.distro == "jazzy":
        assert all(t.stamp_ns > 0 for t in twists)  # TwistStamped, stamped when sent
    if wire.attached:
        atts = [a for _, a in robot.received]
        assert [a.sequence for a in atts if a] == [1, 2, 3, 4, 5]  # from 1, +1 per sample
        assert {a.gid for a in atts if a} == {driver.gid} and driver.gid == ros2.gid_for(
            driver.tokens[1]
        )
    else:
        assert driver.cmd_key == "tb1/cmd_vel"


def test_samples_without_a_valid_attachment_are_dropped_by_the_robot() -> None:
    """What rmw_zenoh does with a plain put: our fake robot must be that strict."""
    wire = ros2.Wire(distro="jazzy", transport="rmw_zenoh")
    robot = FakeRobot(wire=wire, namespace="/tb1")
    with two_sessions() as (rs, fs):
        declared = robot.declare(rs)
        key = wire.key("/tb1/cmd_vel", ros2.TWIST_STAMPED)
        data = ros2.encode_cmd_vel("jazzy", 0.1, 0.0, stamp_ns=1)
        time.sleep(0.3)
        fs.put(key, data)  # no attachment
        fs.put(key, data, attachment=b"\x01" * 32)  # too short
        fs.put(key, data, attachment=struct.pack("<qqB16s", 1, 2, 24, bytes(16)))  # bad length byte
        assert wait_for(lambda: robot.dropped == 3)
        for d in declared:
            d.undeclare()  # type: ignore[attr-defined]
    assert robot.received == []


def test_liveliness_tokens_show_the_agent_in_the_robots_graph() -> None:
    wire = ros2.Wire(distro="jazzy", transport="rmw_zenoh")
    with two_sessions() as (rs, fs):
        driver = _driver(fs, wire, RateLimitedLog(LOG))
        try:
            time.sleep(0.3)
            tokens = {
                str(r.ok.key_expr) for r in rs.liveliness().get("@ros2_lv/**", timeout=2.0) if r.ok
            }
        finally:
            driver.close()
    zid = str(fs.info.zid())
    assert f"@ros2_lv/0/{zid}/0/0/NN/%/%tb1/conga_agent_tb1" in tokens
    kinds = sorted(t.split("/")[5] for t in tokens)
    assert kinds == ["MP", "MS", "NN"]
    assert any("%tb1%cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/RIHS01_" in t for t in tokens)
    assert any("%tb1%odom/nav_msgs::msg::dds_::Odometry_/RIHS01_" in t for t in tokens)


@pytest.mark.parametrize("wire", [WIRES[0], WIRES[2]], ids=["rmw_zenoh", "bridge"])
def test_odometry_from_the_robot_is_decoded_and_garbage_dropped(wire: ros2.Wire) -> None:
    robot = FakeRobot(wire=wire, namespace="/tb1")
    problems = RateLimitedLog(LOG)
    with two_sessions() as (rs, fs):
        declared = robot.declare(rs)
        driver = _driver(fs, wire, problems)
        try:
            time.sleep(0.3)
            robot.odom(1, 1_000_000_000, 1.0)
            robot.odom(2, 1_010_000_000, 1.1)
            good = ros2.Attachment(sequence=9, source_timestamp_ns=0, gid=bytes(16)).encode()
            if wire.attached:  # bad CDR, with a valid attachment (so the CDR is what is judged)
                robot.odom_pub.put(b"\x00\x01\x00\x00garbage", attachment=good)
            else:
                robot.odom_pub.put(b"\x00\x01\x00\x00garbage")
            if wire.attached:
                robot.odom(3, 1_020_000_000, 1.2, attach=False)  # no attachment: dropped
            robot.odom(4, 1_005_000_000, 9.9)  # stamped before the last: the robot restarted
            got: list[object] = []
            assert wait_for(lambda: len(got.extend(driver.odometry()) or got) >= 3)  # type: ignore[func-returns-value]
        finally:
            driver.close()
            for d in declared:
                d.undeclare()  # type: ignore[attr-defined]
    odoms = got
    assert [o.x_m for o in odoms] == [1.0, 1.1, 9.9]  # type: ignore[attr-defined]
    assert [o.stamp_ns for o in odoms][:2] == [1_000_000_000, 1_010_000_000]  # type: ignore[attr-defined]
    assert odoms[0].theta_rad == pytest.approx(0.25)  # type: ignore[attr-defined]
    assert odoms[0].epoch == odoms[1].epoch != odoms[2].epoch  # type: ignore[attr-defined]
    assert problems.counts.get("odom_decode", 0) == 1
    if wire.attached:
        assert problems.counts.get("odom_attachment", 0) == 1


SITE = """
name = "site"
[fleet]
spacing_m = 1.0
speed_mps = 0.1
[[robots]]
id = "tb0"
driver = "ros2"
[[robots]]
id = "tb1"
driver = "ros2"
[localisation]
source = "{source}"
system = "mock"
{extra}
rotation_rad = 1.5707963267948966
offset_m = [10.0, 0.0]
bodies = {{ tb1 = "robot_one" }}
"""


def _telemetry(tmp_path: Path) -> Telemetry:
    return Telemetry(run_id="t", process="localisation", rrd_path=None)


def _frames(session: zenoh.Session) -> tuple[list[Frame], object]:
    got: list[Frame] = []
    sub = session.declare_subscriber(
        keys.frames("default"), lambda s: got.append(Frame.decode(s.payload.to_bytes()))
    )
    return got, sub


def test_motioncapture_mock_frames(tmp_path: Path) -> None:
    bodies = "tb0(1,2,0,1,0,0,0);robot_one(0,2,0,0.70710678,0,0,0.70710678);other(5,5,5,1,0,0,0)"
    scenario = parse(
        __import__("tomllib").loads(
            SITE.format(
                source="motioncapture",
                extra=f'options = {{ rigid_bodies = "{bodies}", frequency = "100" }}',
            )
        )
    )
    with two_sessions() as (listener, s):
        got, sub = _frames(listener)
        loop = LocalisationLoop(
            scenario=scenario, session=s, telemetry=_telemetry(tmp_path), fleet="default"
        )
        loop.start()
        try:
            deadline = time.monotonic() + 10
            while len(got) < 10 and time.monotonic() < deadline:
                loop.step(0.05)
        finally:
            loop.close()
            sub.undeclare()  # type: ignore[attr-defined]
    assert len(got) >= 10
    f = got[-1]
    assert f.source == "mock" and [b.robot_id for b in f.bodies] == ["tb0", "tb1"]
    tb0, tb1 = f.bodies
    # rotated by 90 deg, then shifted 10 m in x: (1, 2) -> (-2, 1) -> (8, 1)
    assert (tb0.valid, round(tb0.x_m, 6), round(tb0.y_m, 6)) == (True, 8.0, 1.0)
    assert tb0.theta_rad == pytest.approx(1.5707963, abs=1e-6)
    assert (round(tb1.x_m, 6), round(tb1.y_m, 6)) == (8.0, 0.0)
    assert tb1.theta_rad == pytest.approx(3.14159265, abs=1e-5) or tb1.theta_rad == pytest.approx(
        -3.14159265, abs=1e-5
    )
    assert [x.frame for x in got] == sorted(x.frame for x in got)
    assert loop._framer.unknown_bodies >= 10  # "other" is nobody's


def test_motioncapture_mock_missing_body_is_invalid(tmp_path: Path) -> None:
    scenario = parse(
        __import__("tomllib").loads(
            SITE.format(
                source="motioncapture",
                extra='options = { rigid_bodies = "tb0(1,2,0,1,0,0,0)", frequency = "100" }',
            )
        )
    )
    with two_sessions() as (listener, s):
        got, sub = _frames(listener)
        loop = LocalisationLoop(
            scenario=scenario, session=s, telemetry=_telemetry(tmp_path), fleet="default"
        )
        loop.start()
        try:
            deadline = time.monotonic() + 10
            while len(got) < 3 and time.monotonic() < deadline:
                loop.step(0.05)
        finally:
            loop.close()
            sub.undeclare()  # type: ignore[attr-defined]
    assert [b.valid for b in got[-1].bodies] == [True, False]


@pytest.mark.parametrize("per_body", [False, True], ids=["NamedPoseArray", "PoseStamped"])
def test_ros2_poses_become_frames(tmp_path: Path, per_body: bool) -> None:
    extra = 'pose_topic = "/{name}/pose"' if per_body else 'topic = "/poses"'
    scenario = parse(__import__("tomllib").loads(SITE.format(source="ros2", extra=extra)))
    wire = ros2.Wire(distro="jazzy", transport="rmw_zenoh")
    q = ros2.quaternion_of(0.0)
    with two_sessions() as (node, s):
        got, sub = _frames(node)
        loop = LocalisationLoop(
            scenario=scenario, session=s, telemetry=_telemetry(tmp_path), fleet="default"
        )
        loop.start()
        try:
            time.sleep(0.3)
            att = ros2.Attachment(sequence=1, source_timestamp_ns=0, gid=bytes(16)).encode()
            for k in range(5):
                stamp = 1_000_000_000 + k * 10_000_000
                poses = (ros2.NamedPose(name="tb0", x_m=1.0 + k, y_m=2.0, z_m=0.0, q=q),
                         ros2.NamedPose(name="robot_one", x_m=0.0, y_m=2.0, z_m=0.0, q=q))  # fmt: skip
                if per_body:
                    for p in poses:
                        key = wire.key(f"/{p.name}/pose", ros2.POSE_STAMPED)
                        node.put(
                            key,
                            ros2.encode_pose_stamped("jazzy", stamp, "world", p),
                            attachment=att,
                        )
                else:
                    key = wire.key("/poses", ros2.NAMED_POSE_ARRAY)
                    data = ros2.encode_named_pose_array(
                        "jazzy", ros2.PoseArray(stamp_ns=stamp, frame_id="world", poses=poses)
                    )
                    node.put(key, data, attachment=att)
                    node.put(key, data)  # no attachment: dropped, as rmw_zenoh does
                deadline = time.monotonic() + 0.2
                while time.monotonic() < deadline:
                    loop.step(0.01)
            deadline = time.monotonic() + 2
            while not got and time.monotonic() < deadline:
                loop.step(0.05)
        finally:
            loop.close()
            sub.undeclare()  # type: ignore[attr-defined]
    assert got
    last = got[-1]
    assert last.stamp_ns == 1_040_000_000
    assert all(b.valid for b in last.bodies)
    assert last.bodies[0].x_m == pytest.approx(-2.0 + 10.0) and last.bodies[0].y_m == pytest.approx(
        5.0
    )
    if not per_body:
        assert len(got) == 5  # one frame per array; the copies without attachment were dropped
