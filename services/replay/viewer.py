"""`conga replay RUN_DIR`: the Rerun viewer on the run's recording, bound to 127.0.0.1, with the
default blueprint framed on the run's robots (:func:`services.telemetry.viewer.open_replay`)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from conga.scenario import ScenarioError, load
from services.telemetry import TelemetryError
from services.telemetry.viewer import open_replay

log = logging.getLogger(__name__)


def recording_of(run_dir: Path) -> Path:
    """The run's ``recording.rrd``; a ValueError a person can act on when it is not there."""
    if not run_dir.is_dir():
        raise ValueError(f"run directory {run_dir} does not exist (runs are under runs/<run>)")
    rrd = run_dir / "recording.rrd"
    if not rrd.is_file():
        raise ValueError(
            f"{rrd} not found: the run did not finish merging its recordings "
            f"(the parts are {', '.join(sorted(p.name for p in run_dir.glob('*.rrd'))) or 'absent'})"
        )
    return rrd


def robot_order(run_dir: Path) -> list[str] | None:
    """The robots in line order from the run's scenario copy (None without one)."""
    scenario = run_dir / "scenario.toml"
    if not scenario.is_file():
        return None
    try:
        return list(load(scenario).robot_ids)
    except ScenarioError as exc:
        log.warning("%s unreadable (%s); robots in sorted order", scenario, exc)
        return None


def main(ns: argparse.Namespace) -> int:
    try:
        rrd = recording_of(Path(ns.run_dir))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        return open_replay(rrd, robot_ids=robot_order(Path(ns.run_dir)), port=ns.port)
    except TelemetryError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
