"""`conga report RUN_DIR`: metrics and plots of a run, from its Rerun recording.

Errors are ground truth (mocap_sim's ``robots/<id>/truth/*``; on a site without a simulator, the
localisation's measurement) against the references the coordinator sent (``robots/<id>/reference/*``)
at the same stamps, after a convergence window. Gaps come from the coordinator's measured arc-length
positions; separations from ground truth. Writes ``RUN_DIR/metrics.json`` (schema 1) and PNG plots
like the paper's figures. Parts: :mod:`.extract` (series and events out of the recording),
:mod:`.metrics`, :mod:`.plots`, :mod:`.table`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from conga.scenario import load
from services.report.extract import ReportError, normalised
from services.report.metrics import compute_metrics
from services.report.plots import plot
from services.report.table import format_table, json_safe
from services.telemetry import read_recording

__all__ = ["ReportError", "compute_metrics", "format_table", "json_safe", "report"]


def report(run_dir: Path, *, clock: str | None = None) -> dict[str, Any]:
    rrd = run_dir / "recording.rrd"
    scenario_file = run_dir / "scenario.toml"
    if not rrd.exists():
        raise ReportError(f"{rrd} not found (run `conga launch` first, or merge the .rrd files)")
    if not scenario_file.exists():
        raise ReportError(f"{scenario_file} not found (conga launch copies the scenario there)")
    scenario = load(scenario_file)
    meta_file = run_dir / "run.json"
    meta = json.loads(meta_file.read_text()) if meta_file.exists() else {}
    rec = normalised(read_recording(rrd))
    metrics = compute_metrics(
        rec, scenario, clock or meta.get("clock", scenario.run.clock), meta.get("faults", [])
    )
    metrics = json_safe(metrics)
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=False))
    plot(rec, scenario, run_dir)
    return metrics
