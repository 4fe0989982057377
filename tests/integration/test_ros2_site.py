"""The whole real-hardware path on one machine (deploy/scenarios/tb3_ros2.toml): the simulator
stands in for four ROS 2 TurtleBot3s and a ROS 2 mocap node; agents with the ros2 driver, the
localisation bridge, rmw_zenoh's wire end to end, realtime."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fleet import finish, launch

pytestmark = pytest.mark.integration

SCENARIO = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "tb3_ros2.toml"


def test_tb3_ros2_stand_in_tracks(tmp_path: Path) -> None:
    run = tmp_path / "run"
    proc = launch(SCENARIO, run, "--duration", "16")
    out = finish(proc, timeout_s=300)
    assert proc.returncode == 0, out
    metrics = json.loads((run / "metrics.json").read_text())
    meta = json.loads((run / "run.json").read_text())
    assert meta["clock"] == "realtime"
    assert set(meta["exit_codes"]) == {
        "localisation", "coordinator", "robot_agent_tb0", "robot_agent_tb1", "robot_agent_tb2",
        "robot_agent_tb3", "teleop", "mocap_sim",
    }  # fmt: skip
    for rid, r in metrics["robots"].items():
        assert r["pos_err_rms_m"] <= 0.02, (rid, r)
    assert metrics["min_separation_m"] >= 0.8 * 1.0
    # The commands went over the ROS 2 wire: the stand-in got them, the agents' logs say ros2.
    for rid in ("tb0", "tb1", "tb2", "tb3"):
        assert "ros2 driver" in (run / f"robot_agent_{rid}.log").read_text()
    loc_log = (run / "localisation.log").read_text()
    assert "poses/motion_capture_tracking_interfaces::msg::dds_::NamedPoseArray_" in loc_log
