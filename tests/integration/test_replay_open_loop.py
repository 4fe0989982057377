"""`conga replay RUN --out NEW`: a short lockstep run of tb3_conga fed through fresh cores again.

With the recorded settings every command comes out bit for bit as the run sent it (the replayed
u/ω equal the recording's ``robots/<id>/cmd`` series); with another law they differ, finitely,
while the coordinator's references (not changed) stay identical.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fleet import finish, launch

from conga import entities
from services.cli import main as cli
from services.telemetry import read_recording

pytestmark = pytest.mark.integration

SCENARIO = Path(__file__).parents[2] / "deploy" / "scenarios" / "tb3_conga.toml"
ROBOTS = ("tb0", "tb1", "tb2", "tb3")
DURATION_S = 6.0


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("replay") / "run"
    proc = launch(SCENARIO, run, "--clock", "lockstep", "--duration", str(DURATION_S))
    out = finish(proc)
    assert proc.returncode == 0, out
    assert sorted(p.name for p in (run / "inputs").iterdir()) == [
        "coordinator.msgpack",
        *(f"robot_agent_{r}.msgpack" for r in ROBOTS),
    ]
    return run


def replay(run: Path, out: Path, *extra: str) -> dict:
    env = dict(os.environ, RERUN_ANALYTICS="0")
    argv = [sys.executable, "-m", "services.cli", "replay", str(run), "--out", str(out), *extra]
    proc = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "parted at" in proc.stdout  # the table
    return json.loads((out / "replay.json").read_text())


def test_the_recorded_settings_reproduce_every_command_exactly(
    run_dir: Path, tmp_path: Path
) -> None:
    m = replay(run_dir, tmp_path / "same")
    assert m["clock"] == "lockstep" and m["exact"] is True and m["torn_bytes"] == {}
    frames = round(DURATION_S * 120)
    assert m["coordinator_frames"] >= frames - 2
    recorded = read_recording(run_dir / "recording.rrd")
    replayed = read_recording(tmp_path / "same" / "replay.rrd")
    for rid in ROBOTS:
        r = m["robots"][rid]
        assert r["identical"] is True and r["sent_identical"] is True, rid
        assert r["frames"] >= frames - 2, rid
        assert r["u_diff_max_mps"] == 0.0 and r["omega_diff_max_radps"] == 0.0
        assert r["status_differs"] == 0 and r["recorded_reference_used"] == 0
        assert r["parted"] is None and r["reference"]["parted"] is None
        assert r["reference"]["s_diff_max_m"] == 0.0 and r["reference"]["frames"] >= frames - 2
        assert r["settings"]["law"] == "paper"
        # Against what the run sent (the agent's recording; its last row is close()'s zero).
        for name in ("u", "omega"):
            t_run, v_run = recorded.series(entities.robot_series(rid, "cmd", name))
            t_new, v_new = replayed.series(entities.robot_series(rid, "cmd", name))
            n = r["frames"]
            assert len(v_new) == n and len(v_run) in (n, n + 1), (rid, name)
            np.testing.assert_array_equal(t_new, t_run[:n])
            assert np.array_equal(v_new, v_run[:n]), (rid, name)  # bit for bit
            assert np.count_nonzero(v_new) > n // 2  # the robots drove


def test_the_frenet_law_differs_finitely_and_only_downstream(run_dir: Path, tmp_path: Path) -> None:
    m = replay(run_dir, tmp_path / "frenet", "--law", "frenet")
    assert m["exact"] is False and m["overrides"]["law"] == "frenet"
    for rid in ROBOTS:
        r = m["robots"][rid]
        assert r["settings"]["law"] == "frenet"
        assert 0.0 < r["u_diff_max_mps"] < 0.5 and math.isfinite(r["u_diff_rms_mps"]), rid
        assert 0.0 < r["omega_diff_max_radps"] < 3.0, rid
        assert r["parted"] is not None and r["parted"]["t_s"] <= DURATION_S
        assert r["reference"]["s_diff_max_m"] == 0.0  # the coordinator was not changed
    gains = replay(run_dir, tmp_path / "gains", "--gains", "lambda3=1.0")
    for rid in ROBOTS:  # a weaker along-track gain: larger speed differences than the law's
        assert gains["robots"][rid]["settings"]["gains"]["lambda3"] == 1.0
        assert gains["robots"][rid]["u_diff_max_mps"] > m["robots"][rid]["u_diff_max_mps"]


def test_clear_errors(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "out")
    assert cli(["replay", str(tmp_path / "nowhere"), "--out", out]) == 2
    assert "no such run directory" in capsys.readouterr().err
    old = tmp_path / "old"
    old.mkdir()
    (old / "scenario.toml").write_text((run_dir / "scenario.toml").read_text())
    assert cli(["replay", str(old), "--out", out]) == 2
    assert "re-record it with this version" in capsys.readouterr().err
    assert cli(["replay", str(run_dir), "--out", out, "--law", "pid"]) == 2
    assert "known: frenet, paper" in capsys.readouterr().err
    assert cli(["replay", str(run_dir), "--out", out, "--gains", "kp=1"]) == 2
    assert "known: lambda1, lambda2, lambda3" in capsys.readouterr().err
    assert cli(["replay", str(run_dir), "--out", out, "--gains", "lambda1=fast"]) == 2
    assert "NAME=VALUE" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
