"""`conga replay RUN_DIR` (the viewer): its errors, and the viewer command it runs, bound to
loopback, with a blueprint framed on the run. A fake viewer stands in for rerun (no window)."""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import sys
import textwrap

import pytest

import services.telemetry as tm
from conga import entities
from services import cli
from services.replay import viewer as replay_viewer
from services.telemetry import viewer as tv

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _ns(run_dir: pathlib.Path, port: int | None = None) -> argparse.Namespace:
    return argparse.Namespace(run_dir=run_dir, out=None, port=port)


def _run_dir(tmp_path: pathlib.Path) -> pathlib.Path:
    """A finished run of two robots (b leads, then a: not sorted) with its scenario copy."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    tel = tm.Telemetry(run_id="replay-test", process="all", rrd_path=run_dir / "all.rrd")
    tel.log_scene({"b": "turtlebot3", "a": "turtlebot3"})
    for k in range(50):
        tel.set_time(k * 10_000_000)
        for i, rid in enumerate(("b", "a")):
            tel.log_truth(rid, 2.0 + 0.01 * k - i, 1.0, 0.0)
            tel.log_reference(rid, 2.0 + 0.01 * k - i, 1.0, 0.0, 0.01 * k)
    tel.close()
    tm.merge_recordings([run_dir / "all.rrd"], run_dir / "recording.rrd")
    (run_dir / "all.rrd").unlink()
    scenario = (ROOT / "deploy" / "scenarios" / "tb3_conga.toml").read_text()
    # the same scenario with two robots, b leading
    head, _, tail = scenario.partition("[[robots]]")
    robots = (
        '[[robots]]\nid = "b"\nkind = "turtlebot3"\n\n[[robots]]\nid = "a"\nkind = "turtlebot3"\n\n'
    )
    tail = tail[tail.index("[path]") :]
    (run_dir / "scenario.toml").write_text(head + robots + tail)
    return run_dir


def test_a_missing_run_dir_exits_2_with_a_message(
    tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "no-such-run"
    assert replay_viewer.main(_ns(missing)) == 2
    err = capsys.readouterr().err
    assert "error:" in err and str(missing) in err and "does not exist" in err
    assert cli.main(["replay", str(missing)]) == 2
    assert str(missing) in capsys.readouterr().err


def test_a_run_dir_without_its_recording_exits_2_naming_it(
    tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "mocap_sim.rrd").write_bytes(b"")
    assert replay_viewer.main(_ns(tmp_path)) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "recording.rrd") in err and "mocap_sim.rrd" in err


def test_the_viewer_command_binds_loopback() -> None:
    rrd, rbl = pathlib.Path("/runs/r/recording.rrd"), pathlib.Path("/tmp/x/replay.rbl")
    cmd = tv.replay_command(rrd, rbl)
    assert cmd[: len(tv.rerun_cli_command())] == tv.rerun_cli_command()
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    assert cmd[cmd.index("--port") + 1] == "0"  # a free port, never the shared default 9876
    assert cmd[-2:] == [str(rrd), str(rbl)]
    fixed = tv.replay_command(rrd, None, port=9911)
    assert fixed[fixed.index("--port") + 1] == "9911" and fixed[-1] == str(rrd)
    assert "0.0.0.0" not in " ".join(cmd + fixed)
    with pytest.raises(tm.TelemetryError, match=r"port must be in 1\.\.65535, got 70000"):
        tv.replay_command(rrd, rbl, port=70000)


_FAKE_VIEWER = textwrap.dedent(
    """
    import json, pathlib, sys
    args = sys.argv[1:]
    rbl = pathlib.Path(args[-1])
    out = pathlib.Path(sys.argv[0]).with_name("viewer_args.json")
    out.write_text(json.dumps({"args": args, "rbl_magic": rbl.read_bytes()[:4].decode()}))
    sys.exit(7)
    """
)


def test_replay_runs_the_viewer_in_the_foreground_with_a_framed_blueprint(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run_dir = _run_dir(tmp_path)
    fake = tmp_path / "fake_viewer.py"
    fake.write_text(_FAKE_VIEWER)
    monkeypatch.setattr(tv, "rerun_cli_command", lambda: [sys.executable, str(fake)])
    blueprints: list[tuple[list[str], object]] = []
    real = tv.write_replay_blueprint

    def spy(rrd: pathlib.Path, out: pathlib.Path, robot_ids: list[str] | None = None) -> object:
        blueprints.append((list(robot_ids or []), out))
        return real(rrd, out, robot_ids)

    monkeypatch.setattr(tv, "write_replay_blueprint", spy)
    assert replay_viewer.main(_ns(run_dir, port=9912)) == 7  # the viewer's own exit code
    seen = json.loads((tmp_path / "viewer_args.json").read_text())
    args = seen["args"]
    assert args[args.index("--bind") + 1] == "127.0.0.1"
    assert args[args.index("--port") + 1] == "9912"
    assert args[-2] == str(run_dir / "recording.rrd")
    assert seen["rbl_magic"] == "RRF2"  # a Rerun blueprint file was there while it ran
    assert blueprints[0][0] == ["b", "a"]  # the scenario's line order (the map's colours)
    assert not pathlib.Path(args[-1]).exists()  # and is gone with the viewer


def test_robot_order_comes_from_the_scenario_else_none(tmp_path: pathlib.Path) -> None:
    run_dir = _run_dir(tmp_path)
    assert replay_viewer.robot_order(run_dir) == ["b", "a"]
    shutil.copy(run_dir / "recording.rrd", tmp_path / "recording.rrd")
    assert replay_viewer.robot_order(tmp_path) is None
    rec = tm.read_recording(run_dir / "recording.rrd")
    assert tv.robot_ids_of(rec.entities) == ["a", "b"]
    assert entities.world_robot("a", "truth") in rec.entities
