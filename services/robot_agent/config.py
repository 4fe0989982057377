"""robot_agent settings: the agent core's (law, gains, limits, filter, stale-input rule) from the
scenario, and the service's own (driver, how long to wait for references, the watchdog)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from conga.agent import AgentConfig, AgentConfigError
from conga.agent.config import from_scenario as agent_config
from conga.scenario import CLOCKS, Scenario

__all__ = ["AgentConfigError", "ServiceConfig", "from_scenario"]

LOCKSTEP_WAIT_S = 0.5
"""Lockstep: wall time to wait for a frame's references (the clock waits for every command)."""
REALTIME_WAIT_SHARE = 0.5
"""Realtime: wait at most this share of a frame period for a frame's references."""
REALTIME_WATCHDOG_S = 0.25
"""Realtime: zero within this of the last frame or references (the issue's bar is 0.3 s)."""
LOCKSTEP_WATCHDOG_S = 1.0
"""Lockstep: longer than a lockstep wait for references, so waiting is not taken for a stop."""


@dataclass(frozen=True, kw_only=True)
class ServiceConfig:
    agent: AgentConfig
    driver: str = "sim"
    clock: str = "lockstep"
    reference_wait_s: float = LOCKSTEP_WAIT_S
    """Wall time to wait for a frame's references before computing with the newest fresh ones."""
    watchdog_s: float = 0.25
    """Wall time without a frame or without references after which the robot is sent zero."""
    watchdog_repeat_s: float = 0.1
    """While the watchdog holds, the zero command is repeated this often (a lossy link)."""
    status_period_s: float = 0.2
    bounds_m: tuple[float, float, float, float] = (-1.0e4, -1.0e4, 1.0e4, 1.0e4)

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise AgentConfigError(f"clock: must be one of {CLOCKS}, got {self.clock!r}")
        for name in ("watchdog_s", "watchdog_repeat_s", "status_period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise AgentConfigError(f"{name}: must be > 0 and finite, got {value!r}")
        if not (math.isfinite(self.reference_wait_s) and self.reference_wait_s >= 0):
            raise AgentConfigError(
                f"reference_wait_s: must be >= 0 and finite, got {self.reference_wait_s!r}"
            )

    @property
    def robot_id(self) -> str:
        return self.agent.robot_id

    @property
    def status_period_ns(self) -> int:
        return round(self.status_period_s * 1e9)


def from_scenario(
    scenario: Scenario,
    scenario_path: Path,
    robot_id: str,
    *,
    clock: str | None = None,
    stale_s: float = 0.2,
    law: str | None = None,
    reference_wait_s: float | None = None,
    watchdog_s: float | None = None,
    driver: str | None = None,
) -> ServiceConfig:
    """The agent of ``robot_id`` in ``scenario``; raise AgentConfigError a person can act on."""
    try:
        agent = agent_config(scenario, robot_id, law=law, stale_s=stale_s)
    except AgentConfigError as exc:
        raise AgentConfigError(f"{scenario_path.name}: {exc}") from None
    clock = clock or scenario.run.clock
    if reference_wait_s is None:
        period = 1.0 / scenario.mocap.rate_hz
        reference_wait_s = LOCKSTEP_WAIT_S if clock == "lockstep" else REALTIME_WAIT_SHARE * period
    if watchdog_s is None:
        watchdog_s = LOCKSTEP_WATCHDOG_S if clock == "lockstep" else REALTIME_WATCHDOG_S
    return ServiceConfig(
        agent=agent,
        driver=scenario.robot(robot_id).driver if driver is None else driver,
        clock=clock,
        reference_wait_s=reference_wait_s,
        watchdog_s=watchdog_s,
        bounds_m=scenario.site.bounds_m,
    )
