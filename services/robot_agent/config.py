"""robot_agent settings: one robot's law, gains, limits, filter and watchdogs (scenario + CLI)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from conga.control import LAWS, LIMITS, Gains, Limits
from conga.pose_filter import FilterConfig
from conga.scenario import Scenario

"""Velocity limits per robot kind; a kind missing here cannot be driven yet."""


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
    """An input older than this (simulation time) makes the agent command zero."""
    reference_wait_s: float = 0.5
    """Wall time to wait for the reference of a tick before computing with the latest one."""
    status_period_s: float = 0.1
    frame_step_rad: float = math.pi / 4
    frame_switch_rad: float = math.pi / 3
    driver: str = "sim"

    def __post_init__(self) -> None:
        if self.law not in LAWS:
            raise AgentConfigError(f"law: must be one of {sorted(LAWS)}, got {self.law!r}")
        for name in ("stale_s", "status_period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise AgentConfigError(f"{name}: must be > 0 and finite, got {value!r}")
        if not (math.isfinite(self.reference_wait_s) and self.reference_wait_s >= 0):
            raise AgentConfigError(
                f"reference_wait_s: must be >= 0 and finite, got {self.reference_wait_s!r}"
            )

    @property
    def stale_ns(self) -> int:
        return round(self.stale_s * 1e9)

    @property
    def status_period_ns(self) -> int:
        return round(self.status_period_s * 1e9)


def from_scenario(
    scenario: Scenario,
    scenario_path: Path,
    robot_id: str,
    *,
    stale_s: float = 0.2,
    law: str | None = None,
    reference_wait_s: float = 0.5,
    driver: str = "sim",
) -> AgentConfig:
    """The agent of ``robot_id`` in ``scenario``; raise AgentConfigError a person can act on."""
    spec = next((r for r in scenario.robots if r.robot_id == robot_id), None)
    if spec is None:
        raise AgentConfigError(
            f"robot id {robot_id!r} is not in {scenario_path.name}; "
            f"known: {', '.join(scenario.robot_ids)}"
        )
    limits = LIMITS.get(spec.kind)
    if limits is None:
        raise AgentConfigError(
            f"robot {robot_id!r} in {scenario_path.name} is a {spec.kind!r}: the robot agent "
            f"cannot drive that kind yet (no velocity limits for it); supported kinds: "
            f"{', '.join(sorted(LIMITS))}"
        )
    return AgentConfig(
        robot_id=robot_id,
        kind=spec.kind,
        law=spec.law if law is None else law,
        gains=spec.gains,
        limits=limits,
        filter=FilterConfig.for_noise(scenario.mocap.noise_std_m),
        stale_s=stale_s,
        reference_wait_s=reference_wait_s,
        driver=driver,
    )
