"""Where the line starts on a site without a simulator: from the robots as they are measured.

The path starts as a straight line through the leader along its heading, running on ``goal_m``
ahead of it and back far enough behind the tail (the paper's initial configuration, with the
robots where they stand rather than where a scenario put them). The robots must be in line order
along it: each one behind the one before it, by a fifth of the spacing at least, and none more
than a spacing off the line; otherwise :class:`~conga.tomlcheck.ScenarioError` says which robot
is out of place, so the operator can move it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from conga.geometry import Pose2D
from conga.path import Path
from conga.scenario import Scenario
from conga.tomlcheck import ScenarioError

_BEHIND_MARGIN_M = 1.0
_MIN_GAP_SHARE = 0.2
_MAX_OFF_LINE_SHARE = 1.0


def path_from_poses(scenario: Scenario, poses: Mapping[str, Pose2D]) -> tuple[Path, float]:
    """The start-up path and the leader's arc length on it, from the robots' measured poses."""
    ids = scenario.robot_ids
    missing = [rid for rid in ids if rid not in poses]
    if missing:
        raise ScenarioError(f"robots not seen by the localisation: {', '.join(missing)}")
    spacing = scenario.fleet.spacing_m
    lead = poses[ids[0]]
    cx, cy = math.cos(lead.theta_rad), math.sin(lead.theta_rad)
    behind = 0.0
    for i, rid in enumerate(ids[1:], start=1):
        p = poses[rid]
        along = (lead.x_m - p.x_m) * cx + (lead.y_m - p.y_m) * cy
        off = -(lead.x_m - p.x_m) * cy + (lead.y_m - p.y_m) * cx
        if along < behind + _MIN_GAP_SHARE * spacing:
            before = ids[i - 1]
            raise ScenarioError(
                f"robots are not in line order: {rid} is {along:.2f} m behind the leader "
                f"{ids[0]} along its heading, but must stand behind {before} (at {behind:.2f} m) "
                f"by {_MIN_GAP_SHARE * spacing:.2f} m at least; line them up in the order of "
                "[[robots]], the leader first, facing the way to go"
            )
        if abs(off) > _MAX_OFF_LINE_SHARE * spacing:
            raise ScenarioError(
                f"{rid} stands {abs(off):.2f} m to the side of the line behind the leader "
                f"{ids[0]} (at most {_MAX_OFF_LINE_SHARE * spacing:.2f} m); line the robots up"
            )
        behind = along
    back = behind + _BEHIND_MARGIN_M
    start = (lead.x_m - back * cx, lead.y_m - back * cy)
    return Path.straight(start, lead.theta_rad, back + scenario.path.goal_m), back
