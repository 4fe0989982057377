"""The real fleet: `conga launch` spawns every process over Zenoh on loopback (lockstep, short runs)."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest
from fleet import finish, launch

from conga import entities
from services.telemetry import read_recording

pytestmark = pytest.mark.integration

SCENARIO = """
name = "it_{name}"
[fleet]
spacing_m = 1.0
speed_mps = 0.18
propagation = "{propagation}"
[[robots]]
id = "a"
[[robots]]
id = "b"
[[robots]]
id = "c"
[mocap]
profile = "optical"
seed = 3
[teleop]
script = [{{ t_s = 3.0, turn_rad = 0.4 }}, {{ t_s = 6.5, speed_mps = 0.12 }}]
[run]
duration_s = {duration}
clock = "lockstep"
"""

SCENARIOS = Path(__file__).parents[2] / "deploy" / "scenarios"
CHILDREN = {"coordinator", "mocap_sim", "teleop", "robot_agent_a", "robot_agent_b", "robot_agent_c"}


def write_scenario(
    tmp_path: Path, name: str, propagation: str = "spatial", duration: float = 9.0
) -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(SCENARIO.format(name=name, propagation=propagation, duration=duration))
    return p


def test_lockstep_run_meets_the_bars(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    proc = launch(write_scenario(tmp_path, "bars"), run_dir)
    out = finish(proc)
    assert proc.returncode == 0, out
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["exit_codes"] == dict.fromkeys(CHILDREN, 0)
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["schema"] == 1 and m["clock"] == "lockstep"
    assert m["sim_duration_s"] == pytest.approx(9.0, abs=0.05)
    for rid, r in m["robots"].items():
        assert r["pos_err_rms_m"] <= 0.01, rid
        assert r["cross_track_max_m"] <= 0.03, rid
    assert [r["final_role"] for r in m["robots"].values()] == ["leader", "follower", "follower"]
    assert max(abs(m["spacing"]["gap_err_min_m"]), abs(m["spacing"]["gap_err_max_m"])) <= 0.05
    assert m["min_separation_m"] >= 0.8
    turns = [e for e in m["steering_events"] if e["kind"] == "turn"]
    assert len(turns) == 1 and turns[0]["t_s"] == pytest.approx(3.0, abs=0.01)
    assert all(e["settle_s"] is not None and e["settle_s"] <= 1.0 for e in m["steering_events"])
    assert m["deadline_misses"] == 0
    assert m["latency_ms"]["pose_to_cmd_p50"] > 0
    assert (run_dir / "errors.png").stat().st_size > 0 and (run_dir / "xy.png").stat().st_size > 0
    # The merged recording has data from every process of the run.
    rec = read_recording(run_dir / "recording.rrd")
    assert set(rec.processes()) == {*CHILDREN, "launcher"}
    for rid in "abc":
        # 9 s at 120 Hz: truth from mocap_sim's own recording, errors from each agent
        assert len(rec.series(entities.robot_series(rid, "truth", "x"))[0]) > 900
        assert len(rec.series(entities.robot_series(rid, "errors", "e1"))[0]) > 900


def test_uwb_line_follows_within_centimetres(tmp_path: Path) -> None:
    # UWB: 0.1 m noise at 50 Hz. Projected raw, the leader's noisy s moved every follower's
    # reference (measured: followers 13-14 cm RMS, gap errors 16.5 cm RMS, up to 90 cm); the
    # coordinator filters with odometry as the agents do (measured: 1.4-1.8 cm, 1.7 cm, 7.7 cm).
    run_dir = tmp_path / "run"
    proc = launch(SCENARIOS / "tb3_uwb.toml", run_dir)
    out = finish(proc)
    assert proc.returncode == 0, out
    m = json.loads((run_dir / "metrics.json").read_text())
    for rid, r in m["robots"].items():
        assert r["pos_err_rms_m"] <= 0.03, rid
    sp = m["spacing"]
    assert sp["gap_err_rms_m"] <= 0.04
    assert max(abs(sp["gap_err_min_m"]), abs(sp["gap_err_max_m"])) <= 0.15
    assert m["min_separation_m"] >= 0.8


def test_time_baseline_runs_too(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    proc = launch(write_scenario(tmp_path, "time", propagation="time", duration=6.0), run_dir)
    out = finish(proc)
    assert proc.returncode == 0, out
    m = json.loads((run_dir / "metrics.json").read_text())
    assert set(m["robots"]) == {"a", "b", "c"}
    assert m["min_separation_m"] > 0.5


def test_sigterm_stops_every_child_cleanly(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    proc = launch(write_scenario(tmp_path, "term", duration=600.0), run_dir)
    try:
        deadline = time.monotonic() + 120
        # Wait until the fleet is running (the last agent's recording has been created).
        while time.monotonic() < deadline and not (run_dir / "robot_agent_c.rrd").exists():
            time.sleep(0.2)
        time.sleep(3.0)
        proc.send_signal(signal.SIGTERM)
        out = finish(proc, timeout_s=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["exit_codes"] == dict.fromkeys(CHILDREN, 0), out
    assert proc.returncode == 0, out
    rec = read_recording(run_dir / "recording.rrd")
    assert set(rec.processes()) == {*CHILDREN, "launcher"}
