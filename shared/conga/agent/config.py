"""An agent's settings: one robot's law, gains, limits, filter and stale-input rule."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from conga.control import LAWS, Gains, Limits
from conga.kinds import KINDS
from conga.pose_filter import FilterConfig
from conga.scenario import Scenario


class AgentConfigError(ValueError):
    """A robot agent that cannot run as configured (unknown robot, unsupported kind, bad value)."""


@dataclass(frozen=True, kw_only=True)
class AgentConfig:
    robot_id: str
    kind: str
    law: str
    gains: Gains
    limits: Limits
    filter: FilterConfig = field(default_factory=FilterConfig)
    stale_s: float = 0.2
    """A measurement or reference older than this (frame time) makes the agent command zero."""
    frame_step_rad: float = math.pi / 4
    frame_switch_rad: float = math.pi / 3
    frame_change: bool = True
    """The paper law's per-robot working frame (off only to show why it is needed)."""

    def __post_init__(self) -> None:
        if self.law not in LAWS:
            raise AgentConfigError(f"law: must be one of {sorted(LAWS)}, got {self.law!r}")
        if not (math.isfinite(self.stale_s) and self.stale_s > 0):
            raise AgentConfigError(f"stale_s: must be > 0 and finite, got {self.stale_s!r}")

    @property
    def stale_ns(self) -> int:
        return round(self.stale_s * 1e9)


def from_scenario(
    scenario: Scenario, robot_id: str, *, law: str | None = None, stale_s: float = 0.2
) -> AgentConfig:
    """The agent core of ``robot_id`` in ``scenario`` (its kind's limits, its gains and law, the
    filter for the scenario's localisation noise); AgentConfigError naming the robot if unknown."""
    spec = next((r for r in scenario.robots if r.robot_id == robot_id), None)
    if spec is None:
        raise AgentConfigError(
            f"robot id {robot_id!r} is not in scenario {scenario.name!r}; "
            f"known: {', '.join(scenario.robot_ids)}"
        )
    known = KINDS.get(spec.kind)
    if known is None:
        raise AgentConfigError(
            f"robot {robot_id!r} is a {spec.kind!r}: no agent can drive that kind; supported "
            f"kinds: {', '.join(sorted(KINDS))}"
        )
    return AgentConfig(
        robot_id=robot_id,
        kind=spec.kind,
        law=spec.law if law is None else law,
        gains=spec.gains,
        limits=known.limits,
        filter=FilterConfig.for_noise(scenario.mocap.noise_std_m),
        stale_s=stale_s,
    )
