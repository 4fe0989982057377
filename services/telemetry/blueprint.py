"""The default Rerun blueprint of a run's recording."""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

from conga import entities

SIM_TIMELINE = "sim_time"


def default_blueprint(robot_ids: Sequence[str]) -> rrb.Blueprint:
    """Map on the left; errors per robot, commands, gaps and the event log on the right."""
    ids = list(robot_ids)
    for rid in ids:
        entities.part(rid, "robot id")
    errors = [
        rrb.TimeSeriesView(origin=entities.robot_group(rid, "errors"), name=f"{rid} errors")
        for rid in ids
    ]
    speed = [entities.robot_series(rid, "cmd", "u") for rid in ids]
    turn = [entities.robot_series(rid, "cmd", "omega") for rid in ids]
    right = rrb.Vertical(
        rrb.Tabs(*errors, name="Tracking errors"),
        rrb.Horizontal(
            rrb.TimeSeriesView(origin="robots", contents=speed, name="u (m/s)"),
            rrb.TimeSeriesView(origin="robots", contents=turn, name="omega (rad/s)"),
        ),
        rrb.TimeSeriesView(origin=entities.SPACING_PREFIX.rstrip("/"), name="Gaps (m)"),
        rrb.TextLogView(origin=entities.EVENTS_PREFIX.rstrip("/"), name="Events"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=entities.WORLD, name="Map"), right, column_shares=[3, 2]
        ),
        rrb.TimePanel(timeline=SIM_TIMELINE),
    )
