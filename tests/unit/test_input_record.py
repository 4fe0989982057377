"""Input-log records: every kind round-trips exactly, a torn tail is told apart from garbage."""

from __future__ import annotations

import struct

import pytest

from conga import input_record as ir
from conga.messages import (
    BodyPose,
    Frame,
    Odometry,
    References,
    RobotRef,
    Role,
    TeleopCommand,
    TeleopKind,
)

BODY = BodyPose("r0", 0.1 + 1e-17, -2.0 / 3.0, 0.3, True)
REF = RobotRef("r0", 0, Role.LEADER, 1.0 / 3.0, 0.5, 0.25, 0.1, 0.18, 0.01, 0.05, BODY)
TELEOP = TeleopCommand(seq=3, stamp_ns=7, kind=TeleopKind.ESTOP, value=0.0, source="kb")
FRAME = Frame(seq=1, stamp_ns=10, source="mocap", epoch=2, frame=5, sent_ns=11, wall_ns=12,
              bodies=(BODY,))  # fmt: skip
REFERENCES = References(
    seq=1, stamp_ns=10, epoch=4, frame_source="mocap", frame_epoch=2, frame=5, frame_sent_ns=11,
    frame_wall_ns=12, path_id=0, v_cmd_mps=0.18, v_line_mps=0.18, estop=False, refs=(REF,),
)  # fmt: skip
ODOM = Odometry(seq=2, stamp_ns=9, robot_id="r0", epoch=1, x_m=0.1, y_m=0.2, theta_rad=0.3,
                v_mps=0.1, omega_radps=0.0)  # fmt: skip

RECORDS: list[ir.Record] = [
    ir.Header(
        version=ir.FORMAT_VERSION,
        role="agent",
        process="robot_agent_r0",
        clock="lockstep",
        robot_id="r0",
        settings={"agent": {"stale_s": 0.2}},
    ),
    ir.AgentOdometry(stamp_ns=9, x_m=0.1, y_m=0.2, theta_rad=-0.3, epoch=1),
    ir.AgentTeleop(cmd=TELEOP),
    ir.AgentFrame(
        stamp_ns=10,
        measured=BODY,
        reference=REF,
        reference_stamp_ns=10,
        reference_frame=("mocap", 2, 5),
        coordinator_alive=True,
        u_mps=0.1 + 2e-17,
        omega_radps=-0.2,
        status="tracking",
        sent_u_mps=0.1,
        sent_omega_radps=-0.2,
    ),
    ir.AgentFrame(
        stamp_ns=11,
        measured=None,
        reference=None,
        reference_stamp_ns=None,
        reference_frame=None,
        coordinator_alive=False,
        u_mps=0.0,
        omega_radps=0.0,
        status="stale_pose",
        sent_u_mps=0.0,
        sent_omega_radps=0.0,
    ),
    ir.CoreStart(how="scenario", epoch=123),
    ir.CoreStart(
        how="measured", epoch=123, now_s=5.5, poses={"r0": (1.0, 2.0, 0.1)}, alive={"r0": True}
    ),
    ir.CoordinatorOdometry(odom=ODOM),
    ir.CoordinatorTeleop(now_s=1234.000001, cmd=TELEOP),
    ir.CoordinatorAlive(robot_id="r0", alive=False),
    ir.CoordinatorFrame(frame=FRAME, references=REFERENCES),
]


def test_every_record_round_trips_exactly() -> None:
    data = ir.encode(RECORDS)
    records, torn = ir.split(data)
    assert torn == 0
    assert records == RECORDS  # floats too: msgpack float64 is exact
    assert ir.header_of(records) == RECORDS[0]


def test_a_torn_tail_leaves_the_complete_records() -> None:
    data = ir.encode(RECORDS)
    last = len(ir.encode(RECORDS[-1:]))
    for cut in (1, 3, 4, last - 1):
        records, torn = ir.split(data[: len(data) - cut])
        assert records == RECORDS[:-1]
        assert torn == last - cut


def test_garbage_is_an_error_naming_where() -> None:
    good = ir.encode(RECORDS[:2])
    bad = struct.pack("<I", 3) + b"\x93\x01\x02"  # a complete frame that is no record
    with pytest.raises(ir.InputLogError, match=f"record at byte {len(good)}"):
        ir.split(good + bad)
    with pytest.raises(ir.InputLogError, match="length"):
        ir.split(struct.pack("<I", ir.MAX_RECORD_BYTES + 1) + b"x" * 8)


def test_a_log_must_start_with_a_header_of_this_version() -> None:
    with pytest.raises(ir.InputLogError, match="header"):
        ir.header_of(RECORDS[1:])
    with pytest.raises(ir.InputLogError, match="header"):
        ir.header_of([])
    old = ir.Header(version=99, role="agent", process="p", clock="lockstep")
    with pytest.raises(ir.InputLogError, match="format 99"):
        ir.header_of([old])
