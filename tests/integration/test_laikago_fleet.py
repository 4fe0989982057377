"""One Laikago over the real processes: `conga launch` in lockstep, trotting under the MPC, a turn.

Short (8 s of simulated time): the long laikago_conga / mixed_conga runs and their tables are in the
README. Asserts the quadruped stays up, tracks (the issue's 5 cm RMS bar) and settles after the turn.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
from pathlib import Path

import pytest
from fleet import finish, launch

from conga import entities
from services.telemetry import read_recording

pytestmark = pytest.mark.integration

if importlib.util.find_spec("mpc_controller") is None:  # `make test` installs it; CI must have it
    if os.environ.get("CI"):
        raise ImportError("motion_imitation is missing: run `make laikago`")
    pytest.skip("needs the laikago extra (make laikago)", allow_module_level=True)

SCENARIO = """
name = "it_laikago"
[fleet]
spacing_m = 1.2
speed_mps = 0.3
[[robots]]
id = "dog"
kind = "laikago"
[mocap]
profile = "optical"
seed = 5
[teleop]
script = [{ t_s = 3.0, turn_rad = 0.5 }]
[run]
duration_s = 8.0
clock = "lockstep"
physics_hz = 1000.0
"""


def test_one_laikago_follows_a_turn_and_stays_up(tmp_path: Path) -> None:
    scenario = tmp_path / "it_laikago.toml"
    scenario.write_text(SCENARIO)
    run_dir = tmp_path / "run"
    proc = launch(scenario, run_dir)
    out = finish(proc, timeout_s=400.0)
    assert proc.returncode == 0, out
    meta = json.loads((run_dir / "run.json").read_text())
    assert set(meta["exit_codes"].values()) == {0}, meta["exit_codes"]
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["sim_duration_s"] == pytest.approx(8.0, abs=0.05)
    dog = m["robots"]["dog"]
    assert dog["fell"] is False and "FAILURE" not in out
    # (a miss here was seen once in a full suite run and never again: say what the run said)
    logs = "\n".join(
        f"--- {p.name}\n" + p.read_text()[-1500:] for p in sorted(run_dir.glob("*.log"))
    )
    assert dog["pos_err_rms_m"] <= 0.05, (dog, m.get("deadline_misses"), logs)
    assert dog["heading_err_rms_rad"] <= 0.1, (dog, logs)
    (turn,) = m["steering_events"]
    assert turn["kind"] == "turn" and turn["t_s"] == pytest.approx(3.0, abs=0.02)
    assert turn["settle_tol"] == {"laikago": {"pos_m": 0.05, "heading_rad": 0.1}}
    assert turn["settle_s"] is not None and turn["settle_s"] <= 1.0
    # It walked the path: about V_cmd * t along it, and turned by the commanded 0.5 rad.
    rec = read_recording(run_dir / "recording.rrd")
    x, y, theta = (
        rec.series(entities.robot_series("dog", "truth", n))[1] for n in ("x", "y", "theta")
    )
    assert math.hypot(x[-1] - x[0], y[-1] - y[0]) > 0.3 * 5.0
    assert theta[-1] == pytest.approx(0.5, abs=0.1)
