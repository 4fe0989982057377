"""`conga bench`: the quick latency pair runs for real and its output is well formed (the numbers are
not asserted: timings belong in the tables, not in tests); the bench's pure helpers behave."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from conga.scenario import parse
from services.bench import fleet, latency, lease, scale
from services.bench.procstat import ProcSample, window_usage
from services.bench.profile import summarize
from services.bench.table import Table, format_table

LATENCY_COLUMNS = ["path", "hops", "n", "p50 ms", "p90 ms", "p99 ms", "max ms"]


def _run_bench(tmp_path: Path, *args: str, timeout_s: float = 300.0) -> tuple[int, str]:
    env = dict(os.environ, RERUN_ANALYTICS="0", RERUN_TELEMETRY_ENABLED="false")
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "bench", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)  # the bench stops its fleet run on SIGTERM
        try:
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        pytest.fail(f"conga bench did not finish in {timeout_s} s:\n{out}")
    return proc.returncode, out


@pytest.mark.integration
def test_quick_latency_pair_is_well_formed(tmp_path: Path) -> None:
    out_json = tmp_path / "results.json"
    code, out = _run_bench(
        tmp_path, "--quick", "--only", "latency", "--out", str(out_json),
        "--work-dir", str(tmp_path / "work"),
    )  # fmt: skip
    assert code == 0, out
    doc = json.loads(out_json.read_text())
    assert {"date", "machine", "mode", "load_at_start", "load_at_end", "wall_s"} <= set(doc)
    assert doc["mode"] == "quick" and doc["failed"] == []
    table, stages = doc["tables"]  # the comparison, then where the fleet's time goes
    assert table["name"] == stages["name"] == "latency"
    assert table["columns"][: len(LATENCY_COLUMNS)] == LATENCY_COLUMNS
    paths = [r["path"] for r in table["rows"]]
    assert [p.split()[0] for p in paths] == ["zenoh", "zenoh", "fleet"]
    for row in table["rows"]:
        assert isinstance(row["n"], int) and row["n"] > 0, row  # something was measured
        for col in ("p50 ms", "p90 ms", "p99 ms", "max ms", "p50 / ping-pong", "p50 / 3-hop"):
            assert isinstance(row[col], float) and math.isfinite(row[col]), (col, row)
    assert any("target p50" in n for n in table["notes"])
    assert any("target p99" in n for n in table["notes"])
    *hops, whole_label = [r["stage"] for r in stages["rows"]]
    assert [h.split(":")[0] for h in hops] == ["mocap_sim", "coordinator", "agent"]
    assert whole_label.endswith("-> command (the whole)"), whole_label  # frame stamped -> ...
    for row in stages["rows"]:
        assert row["n"] > 0 and math.isfinite(row["p50 ms"]) and row["p50 ms"] >= 0.0, row
    # the stages add up to the whole, per sample, so their medians are close to the whole's
    *parts, whole = stages["rows"]
    assert sum(r["p50 ms"] for r in parts) == pytest.approx(whole["p50 ms"], rel=0.5)
    # The printed tables are the JSON's: Markdown tables with one line per row.
    lines = [ln for ln in out.splitlines() if ln.startswith("| ")]
    assert len(lines) == 2 + len(table["rows"]) + len(stages["rows"])
    assert table["title"] in out and stages["title"] in out


def test_scenario_template_round_trips_through_toml(tmp_path: Path) -> None:
    data = fleet.patched(
        fleet.with_law(fleet.with_robots(fleet.load_template(), 6), "frenet"),
        fleet={"propagation": "time"},
        faults={"events": [{"t_s": 3.0, "kind": "stall", "robot": "tb1", "for_s": 3.0}]},
    )
    path = fleet.write_scenario(tmp_path, "big", data)
    back = tomllib.loads(path.read_text())
    assert back["name"] == "big"
    assert [r["id"] for r in back["robots"]] == [f"tb{i}" for i in range(6)]
    assert back["fleet"]["propagation"] == "time"
    assert back["teleop"]["script"] == fleet.load_template()["teleop"]["script"]
    scenario = parse(back, name="big")
    assert scenario.robot_ids == tuple(f"tb{i}" for i in range(6))
    assert {r.law for r in scenario.robots} == {"frenet"}
    assert [(f.kind, f.robot_id) for f in scenario.faults] == [("stall", "tb1")]


def test_window_usage_is_cpu_time_over_wall_time() -> None:
    samples = [ProcSample(t_s=t, cpu_s=0.25 * t, rss_mb=100.0 + t) for t in range(11)]
    cpu, rss = window_usage(samples, 2.0, 6.0) or (0.0, 0.0)
    assert cpu == pytest.approx(25.0) and rss == pytest.approx(106.0)
    assert window_usage(samples, 20.0, 30.0) is None


def test_profile_summary_categorizes_by_the_innermost_frame(tmp_path: Path) -> None:
    raw = tmp_path / "p.txt"
    raw.write_text(
        "main (a.py:1);RecordingStream.log (rerun_sdk/rerun/recording_stream.py:9) 30\n"
        "main (a.py:1);stepSimulation (pybullet_utils/bullet_client.py:130) 50\n"
        "main (a.py:1);stepSimulation (pybullet_utils/bullet_client.py:130);f (numpy/core/x.py:3) 10\n"
        "main (a.py:1);Mailbox.wait (m.py:180);Condition.wait (threading.py:331) 10\n"
    )
    s = summarize(raw, process="mocap_sim", rate_hz=100.0, duration_s=1.0)
    assert s.samples == 100 and s.active == 90
    assert s.busy_pct == pytest.approx(90.0)
    assert s.categories["physics (pybullet)"] == pytest.approx(100 * 60 / 90)
    assert s.categories["telemetry (rerun)"] == pytest.approx(100 * 30 / 90)
    assert s.top_leaves[0] == ("stepSimulation", pytest.approx(100 * 60 / 90))


def test_profile_summary_knows_the_modules_where_they_are_now(tmp_path: Path) -> None:
    raw = tmp_path / "p.txt"
    raw.write_text(
        "main (a.py:1);Telemetry.log_truth (services/telemetry/writer.py:9) 30\n"
        "main (a.py:1);World.step (services/simulation/world.py:130) 50\n"
        "main (a.py:1);MocapModel.step (services/simulation/noise.py:180) 5\n"
        "main (a.py:1);DiffDriveFirmware.update_odometry (services/simulation/firmware.py:9) 5\n"
        "main (a.py:1);Mailbox.push (services/common/mailbox.py:60) 10\n"
    )
    s = summarize(raw, process="mocap_sim", rate_hz=100.0, duration_s=1.0)
    assert s.active == 100
    assert s.categories["telemetry (rerun)"] == pytest.approx(30.0)
    assert s.categories["physics (pybullet)"] == pytest.approx(50.0)
    assert s.categories["conga maths"] == pytest.approx(10.0)
    assert s.categories["callback hand-off"] == pytest.approx(10.0)


def test_table_prints_as_markdown_with_missing_cells() -> None:
    t = Table(
        name="x",
        title="T",
        columns=("what", "ms"),
        rows=[{"what": "a", "ms": 1.234}, {"what": "b|c", "ms": None}],
    )
    text = format_table(t)
    assert "| a    | 1.23 |" in text and "| b/c  |    - |" in text
    assert t.to_json()["rows"][1]["ms"] is None


def test_a_stall_fault_reaches_mocap_sim_as_a_timed_stall() -> None:
    """The claim benchmark's disturbance: scenario -> launcher FaultEvent -> mocap_sim's schedule."""
    from conga.messages import FaultEvent
    from services import faults
    from services.mocap_sim import fault_events

    data = fleet.patched(
        fleet.with_robots(fleet.load_template(), 3),
        faults={"events": [{"t_s": 3.0, "kind": "stall", "robot": "tb1", "for_s": 2.5}]},
    )
    (spec,) = parse(data, name="stall").faults
    # What the launcher publishes for a kind it does not execute itself.
    event = FaultEvent(
        seq=0, stamp_ns=3_000_000_000, kind=spec.kind, robot_id=spec.robot_id,
        detail=faults.mocap_detail(spec),
    )  # fmt: skip
    fault = fault_events.parse(event, {"tb0", "tb1", "tb2"})
    assert fault is not None and fault.kind == fault_events.STALL
    assert (fault.robot_id, fault.until_s) == ("tb1", pytest.approx(5.5))
    with pytest.raises(fault_events.FaultEventError):
        fault_events.parse(event, {"tb0"})


def _cpu_ticks(pid: int) -> tuple[str, int]:
    """(state, utime + stime in clock ticks) of a live process, from /proc/<pid>/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return fields[0], int(fields[11]) + int(fields[12])


def test_hogs_burn_cpu_while_held_and_are_reaped_after() -> None:
    with lease.hogs(2) as pids:
        assert len(pids) == 2
        # A hog just started may still be loading Python (state D on a busy disk); what counts is
        # that each one is alive and burns CPU while the block holds. Waits for progress, not a time.
        enough = os.sysconf("SC_CLK_TCK") // 5  # 0.2 s of CPU
        for pid in pids:
            deadline = time.monotonic() + 60.0
            state, ticks = _cpu_ticks(pid)
            while ticks < enough and time.monotonic() < deadline:
                assert state not in ("Z", "X"), f"hog {pid} died (state {state})"
                time.sleep(0.05)
                state, ticks = _cpu_ticks(pid)
            assert ticks >= enough, f"hog {pid} burnt only {ticks} ticks of CPU in 60 s"
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)  # killed and reaped: the pid is gone


MS = 1_000_000
# rows (arrival, frame, frame_sent): frame 3's command came twice (the first one counts)
COMMANDS = [
    [15 * MS, 0, 9 * MS],
    [26 * MS, 1, 19 * MS],
    [36 * MS, 3, 28 * MS],
    [39 * MS, 3, 28 * MS],
]


def test_latency_stages_split_each_command_at_its_frame_and_references() -> None:
    ms = MS
    result = fleet.FleetResult(
        name="synthetic",
        run_dir=Path("."),
        returncode=0,
        wall_s=1.0,
        load_before="",
        metrics={},
        mocap={},
        latency_ms=np.zeros(0),
        tick_wall_ns=np.array([10 * ms, 20 * ms, 30 * ms], dtype=np.int64),
        tick_numbers=np.array([0, 1, 3], dtype=np.int64),  # the observer missed frame 2
        commands={"a": np.array(COMMANDS, dtype=np.int64)},
        references={"a": np.array([[12 * ms, 0], [23 * ms, 1], [33 * ms, 3]], dtype=np.int64)},
    )
    parts = latency.stages_ms(result)
    assert parts["mocap_sim"].tolist() == [1.0, 1.0, 2.0]
    assert parts["coordinator"].tolist() == [2.0, 3.0, 3.0]
    assert parts["agent"].tolist() == [3.0, 3.0, 3.0]
    assert parts["total"].tolist() == [6.0, 7.0, 8.0]


def _result(robots: int, lost: int, gap_cm: float | None) -> fleet.FleetResult:
    spacing = {} if gap_cm is None else {"gap_err_min_m": -gap_cm / 100, "gap_err_max_m": 0.0}
    return fleet.FleetResult(
        name="synthetic",
        run_dir=Path("."),
        returncode=0,
        wall_s=1.0,
        load_before="",
        metrics={"robots": {f"r{i}": {} for i in range(robots)}, "spacing": spacing},
        mocap={"ticks": 1000.0, "lost_commands": float(lost)},
        latency_ms=np.zeros(0),
        tick_wall_ns=np.zeros(0, dtype=np.int64),
    )


def test_a_line_holds_with_few_misses_and_small_gaps_and_one_robot_has_no_gap() -> None:
    assert scale.holds(_result(1, 5, None))  # 0.5 % missed, no gap to keep
    assert not scale.holds(_result(1, 20, None))  # 2 % missed
    assert scale.holds(_result(4, 39, 4.0))
    assert not scale.holds(_result(4, 39, 6.0))  # a gap 6 cm off
    assert not scale.holds(_result(4, 39, None))  # followers but no gap figures: unknown


def test_without_an_observer_speed_and_window_come_from_mocap_sims_summary(tmp_path: Path) -> None:
    line = (
        "2026-12-17 19:00:00,000 mocap_sim INFO services.mocap_sim.loop: finished at t=20.008 s: "
        "ticks=2401 frames=2401 lost_commands=0 late_commands=0 deadline_misses=0 overruns=0 "
        "garbage=0 unknown_robot=0 replayed=0 faults=0 bad_faults=0 latency_ms p50=2.01 p99=4.87 "
        "(n=9604) ticking_s=8.004 first_tick_wall_ns=1797531873712773785"
    )
    (tmp_path / "mocap_sim.log").write_text(line + "\n")
    mocap = fleet._mocap_summary(tmp_path / "mocap_sim.log")
    assert mocap["ticking_s"] == 8.004 and mocap["ticks"] == 2401 and mocap["n"] == 9604
    result = fleet.FleetResult(
        name="no-observer", run_dir=tmp_path, returncode=0, wall_s=12.0, load_before="",
        metrics={"robots": {"tb0": {}}}, mocap=mocap, latency_ms=np.zeros(0),
        tick_wall_ns=np.zeros(0, dtype=np.int64),
    )  # fmt: skip
    assert result.ok and result.speed == pytest.approx(20.008 / 8.004)
    assert result.tick_count == 2401
    t0 = 1797531873712773785
    lo, hi = result.window_ns
    assert abs(lo - (t0 + 1_000_000_000)) < 1_000 and abs(hi - (t0 + 8_004_000_000)) < 1_000
    # With an observer its ticks decide, as before.
    seen = dataclasses.replace(result, tick_wall_ns=np.array([0, 5_000_000_000], dtype=np.int64))
    assert seen.ticking_s == 5.0 and seen.tick_count == 2
