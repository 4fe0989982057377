"""Fault scenarios (deploy/scenarios/*.toml) run for real, asserting on metrics.json (issue 5)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from fleet import finish, launch

pytestmark = pytest.mark.integration

SCENARIOS = Path(__file__).parents[2] / "deploy" / "scenarios"
FRAME_S = 1.0 / 120.0  # the scenarios' localisation rate
AGENT_LEASE_S = 0.5


def run(tmp_path: Path, name: str) -> tuple[dict[str, Any], dict[str, Any]]:
    run_dir = tmp_path / name
    proc = launch(SCENARIOS / f"{name}.toml", run_dir)
    out = finish(proc, timeout_s=300)
    assert proc.returncode == 0, out
    meta = json.loads((run_dir / "run.json").read_text())
    metrics = json.loads((run_dir / "metrics.json").read_text())
    return meta, metrics


def live_robots_track(m: dict[str, Any], max_rms_m: float = 0.05) -> None:
    for rid, r in m["robots"].items():
        if r["final_role"] != "lost":
            assert r["pos_err_rms_m"] is not None and r["pos_err_rms_m"] <= max_rms_m, rid


def test_leader_dropout(tmp_path: Path) -> None:
    meta, m = run(tmp_path, "leader_dropout")
    (fault,) = m["faults"]
    assert fault["kind"] == "kill_agent" and fault["robot"] == "tb0"
    assert fault["detected_s"] is not None and fault["detected_s"] <= 0.1
    assert m["robots"]["tb0"]["final_role"] == "lost"
    assert m["robots"]["tb1"]["final_role"] == "leader"
    assert m["final_order"] == ["tb1", "tb2", "tb3"]
    assert fault["recovered_s"] is not None
    assert m["min_separation_m"] >= 0.5
    assert m["min_distance_to_lost_m"] >= 0.3
    live_robots_track(m)
    assert {k: v for k, v in meta["exit_codes"].items() if k != "robot_agent_tb0"} == dict.fromkeys(
        [
            "coordinator",
            "robot_agent_tb1",
            "robot_agent_tb2",
            "robot_agent_tb3",
            "teleop",
            "mocap_sim",
        ],
        0,
    )


def test_leader_hang_detected_within_lease(tmp_path: Path) -> None:
    _, m = run(tmp_path, "leader_hang")
    (fault,) = m["faults"]
    assert fault["detected_s"] is not None
    assert fault["detected_s"] <= AGENT_LEASE_S + FRAME_S
    assert m["robots"]["tb1"]["final_role"] == "leader"
    assert m["min_distance_to_lost_m"] >= 0.3


def test_follower_dropout_gap_closes_without_contact(tmp_path: Path) -> None:
    _, m = run(tmp_path, "follower_dropout")
    (fault,) = m["faults"]
    assert fault["detected_s"] is not None and fault["detected_s"] <= 0.1
    assert m["final_order"] == ["tb0", "tb2", "tb3"]
    assert fault["recovered_s"] is not None
    # the gap (2 m plus the detour) closed to within 5 cm of the spacing and stayed closed: at
    # 0.08 m/s with the line slowed for it, ~25 s (at 0.03 m/s of spare speed it would take 60 s)
    assert fault["gap_closed_s"] is not None and fault["gap_closed_s"] <= 28.0
    assert m["spacing"]["gap_err_min_m"] >= -0.05  # closing up, nobody closed in on the one ahead
    assert m["min_distance_to_lost_m"] >= 0.3
    assert m["min_separation_m"] >= 0.5
    live_robots_track(m)


def test_rejoin_at_the_tail(tmp_path: Path) -> None:
    _, m = run(tmp_path, "rejoin")
    assert m["final_order"][-1] == "tb1"
    assert m["final_order"][0] == "tb0"
    assert m["robots"]["tb1"]["final_role"] == "follower"
    assert m["min_separation_m"] >= 0.5
    (fault,) = m["faults"]
    # it joined ~24 s, followed ~36 s, and closed up to the spacing (measured: by ~42 s)
    assert fault["gap_closed_s"] is not None and fault["gap_closed_s"] <= 41.0


def test_coordinator_restart_stops_then_resumes(tmp_path: Path) -> None:
    _, m = run(tmp_path, "coordinator_restart")
    kill, restart = m["faults"]
    assert kill["kind"] == "kill_coordinator"
    assert kill["detected_s"] is not None and kill["detected_s"] <= 0.3  # every robot stopped
    assert restart["recovered_s"] is not None
    assert all(r["final_role"] != "lost" for r in m["robots"].values())
    assert m["min_separation_m"] >= 0.5


def test_mocap_degradation_and_garbage(tmp_path: Path) -> None:
    meta, m = run(tmp_path, "mocap_degradation")
    assert [f["kind"] for f in m["faults"]] == [
        "mocap_dropout",
        "mocap_delay",
        "garbage",
        "garbage",
    ]
    assert all(code == 0 for code in meta["exit_codes"].values())
    assert all(r["final_role"] != "lost" for r in m["robots"].values())
    for rid, r in m["robots"].items():
        assert r["pos_err_max_m"] < 0.05, rid
    assert m["min_separation_m"] >= 0.8
