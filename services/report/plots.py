"""The report's PNG plots: tracking error per robot vs time (the paper's figure), the gaps vs time
and the XY map. Each robot has the colour the viewer gives it (:func:`robot_color`, by line
order), its end marker too."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from conga import entities
from conga.scenario import Scenario
from services.report.extract import NS, RobotSeries, robot_series, steering_events
from services.telemetry import RecordingData
from services.telemetry.blueprint import robot_color

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


def _pyplot() -> Any:
    """pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def color_of(scenario: Scenario, robot_id: str) -> tuple[float, float, float]:
    """The robot's colour as matplotlib takes it (0..1), the viewer's for the same robot."""
    r, g, b = robot_color(scenario.robot_ids.index(robot_id))
    return (r / 255, g / 255, b / 255)


def _mark_steering(axes: list[Axes], events: list[tuple[float, str, float]]) -> None:
    for t, kind, _ in events:
        for ax in axes:
            ax.axvline(t, color="k" if kind == "turn" else "tab:gray", ls="--", lw=0.6)


def errors_figure(
    series: Mapping[str, RobotSeries | None],
    scenario: Scenario,
    events: list[tuple[float, str, float]],
) -> Figure:
    plt = _pyplot()
    fig, (ax_p, ax_h) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for rid, s in series.items():
        if s is None:
            continue
        color = color_of(scenario, rid)
        ax_p.plot(s.t_s, s.pos_err * 100, label=rid, lw=0.8, color=color)
        ax_h.plot(s.t_s, np.degrees(s.head_err), label=rid, lw=0.8, color=color)
    _mark_steering([ax_p, ax_h], events)
    ax_p.set_ylabel("position error [cm]")
    ax_h.set_ylabel("heading error [deg]")
    ax_h.set_xlabel("simulation time [s] (dashed: steering commands)")
    ax_p.legend(loc="upper right", ncol=4)
    ax_p.set_title(f"{scenario.name}: tracking error per robot (ground truth vs reference)")
    fig.tight_layout()
    return fig


def gaps_figure(
    rec: RecordingData, scenario: Scenario, events: list[tuple[float, str, float]]
) -> Figure:
    """Each follower's gap to the robot ahead (the coordinator's, from measured arc lengths)
    against the fleet's spacing."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 3.5))
    have = set(rec.series_entities())
    for rid in scenario.robot_ids:
        entity = entities.spacing(rid)
        if entity not in have:
            continue
        t_ns, gap_m = rec.series(entity)
        ax.plot(t_ns * NS, gap_m, label=rid, lw=0.8, color=color_of(scenario, rid))
    ax.axhline(scenario.fleet.spacing_m, color="k", lw=0.8, ls=":", label="spacing")
    _mark_steering([ax], events)
    ax.set_xlabel("simulation time [s] (dashed: steering commands)")
    ax.set_ylabel("gap to the robot ahead [m]")
    ax.legend(loc="upper right", ncol=5)
    ax.set_title(f"{scenario.name}: gaps along the path (measured arc length)")
    fig.tight_layout()
    return fig


def xy_figure(series: Mapping[str, RobotSeries | None], scenario: Scenario) -> Figure:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 8))
    for rid, s in series.items():
        if s is None:
            continue
        color = color_of(scenario, rid)
        ax.plot(s.ref[:, 0], s.ref[:, 1], "k-", lw=0.5, alpha=0.4)
        ax.plot(s.truth[:, 0], s.truth[:, 1], lw=1.0, label=rid, color=color)
        ax.plot(s.truth[-1, 0], s.truth[-1, 1], "o", color=color)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend()
    ax.set_title(f"{scenario.name}: XY (thin black: references; dots: where each robot ended)")
    fig.tight_layout()
    return fig


def plot(rec: RecordingData, scenario: Scenario, out_dir: Path) -> list[Path]:
    """errors.png, gaps.png and xy.png in ``out_dir``; the paths written."""
    plt = _pyplot()
    series = {rid: robot_series(rec, rid) for rid in scenario.robot_ids}
    events = steering_events(rec)
    figures = {
        "errors.png": errors_figure(series, scenario, events),
        "gaps.png": gaps_figure(rec, scenario, events),
        "xy.png": xy_figure(series, scenario),
    }
    written = []
    for name, fig in figures.items():
        path = out_dir / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written
