"""The bus on a running fleet (``conga launch --census``): at most 2N + 2 publications per frame
(the frame, the references, N commands, N odometry), the rest at their own low rates."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fleet import finish, launch

pytestmark = pytest.mark.integration

SCENARIO = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "tb3_conga.toml"
DURATION_S = 4.0


def test_messages_per_frame_on_a_running_fleet(tmp_path: Path) -> None:
    proc = launch(SCENARIO, tmp_path / "run", "--duration", str(DURATION_S), "--census")
    out = finish(proc)
    assert proc.returncode == 0, out
    census = json.loads((tmp_path / "run" / "run.json").read_text())["census"]
    n, frames, counts = census["robots"], census["frames"], census["counts"]
    assert n == 4 and frames >= 0.95 * DURATION_S * 120
    per_frame = census["per_frame_publications"]
    assert per_frame <= 2 * n + 2 == census["per_frame_limit"], census
    # Each per-frame kind once per frame (per robot), nothing twice.
    assert counts["references"] <= frames
    assert counts["command"] <= n * frames and counts["odom"] <= n * frames
    assert counts["command"] >= 0.99 * n * frames  # every agent answered every frame
    # Low rates: agent status 5 Hz each, coordinator status 10 Hz, path and roster ~1 Hz.
    sim_s = frames / 120
    assert counts["agent_status"] <= n * (5 * sim_s + 3)
    assert counts["coordinator_status"] <= 10 * sim_s + 2
    assert counts.get("path", 0) + counts.get("roster", 0) <= 2 * (sim_s + 3)
    assert not {"pose", "truth", "tick", "other"} & set(counts), counts
