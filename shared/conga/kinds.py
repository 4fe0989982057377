"""The robot-kind registry: every per-kind fact of the project in one table.

A kind (``turtlebot3``, ``laikago``) has its velocity limits (what its agent clips to and the
coordinator plans with), the paper's Table II gains, the settle tolerance the report holds it to,
its drawn shape, and the fastest an operator may ask of it. A kind not in :data:`KINDS` cannot be
used in a scenario. Mixed fleets take the paper's "mixed" gains (:func:`default_gains`) and the
slowest robot's speed (:func:`line_speed_limit_mps`).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from conga.control import Gains, Limits


@dataclass(frozen=True, kw_only=True)
class Shape:
    """A robot's bounding box for drawing (metres)."""

    length_m: float
    width_m: float
    height_m: float


@dataclass(frozen=True, kw_only=True)
class SettleTolerance:
    """A robot is "settled" within this of its reference (position and heading)."""

    pos_m: float
    heading_rad: float


@dataclass(frozen=True, kw_only=True)
class RobotKind:
    name: str
    limits: Limits
    gains: Gains
    """The paper's Table II gains for a fleet of this kind alone."""
    settle: SettleTolerance
    shape: Shape

    @property
    def max_speed_mps(self) -> float:
        """The fastest forward speed an operator may command (the kind's own limit)."""
        return self.limits.u_max_mps


TURTLEBOT3 = RobotKind(
    name="turtlebot3",
    # TurtleBot3 Burger: 0.22 m/s, 2.84 rad/s, wheel separation 0.160 m (ROBOTIS e-manual).
    limits=Limits(u_max_mps=0.22, omega_max_radps=2.84, wheel_separation_m=0.160),
    gains=Gains(lambda1=4.5, lambda2=7.5, lambda3=2.5),
    settle=SettleTolerance(pos_m=0.02, heading_rad=0.05),
    shape=Shape(length_m=0.14, width_m=0.14, height_m=0.19),
)
LAIKAGO = RobotKind(
    name="laikago",
    # What motion_imitation's MPC trot holds on the simulated Laikago (measured; see the README).
    limits=Limits(u_max_mps=1.0, omega_max_radps=2.0),
    gains=Gains(lambda1=4.5, lambda2=1.5, lambda3=2.5),
    # A walking body sways: the quadruped issue's 5 cm / 0.1 rad.
    settle=SettleTolerance(pos_m=0.05, heading_rad=0.1),
    shape=Shape(length_m=0.6, width_m=0.3, height_m=0.4),
)
KINDS: dict[str, RobotKind] = {k.name: k for k in (TURTLEBOT3, LAIKAGO)}
"""Every robot kind, by name."""
MIXED_GAINS = Gains(lambda1=5.0, lambda2=1.0, lambda3=1.5)
"""The paper's Table II gains for a fleet of several kinds."""


class UnknownKindError(ValueError):
    """A robot kind that is not in the registry."""


def kind(name: str) -> RobotKind:
    """The kind called ``name``; UnknownKindError naming the known ones otherwise."""
    try:
        return KINDS[name]
    except KeyError:
        raise UnknownKindError(
            f"unknown robot kind {name!r}; known: {', '.join(sorted(KINDS))}"
        ) from None


def default_gains(name: str, fleet_kinds: Iterable[str]) -> Gains:
    """The gains a robot of kind ``name`` gets by default in a fleet of ``fleet_kinds``."""
    return MIXED_GAINS if len(set(fleet_kinds)) > 1 else kind(name).gains


def slowest_kind(fleet_kinds: Iterable[str]) -> RobotKind:
    """The kind whose speed limit is the line's (ValueError for an empty fleet)."""
    kinds = [kind(k) for k in fleet_kinds]
    if not kinds:
        raise ValueError("fleet_kinds: a line needs at least one robot")
    return min(kinds, key=lambda k: k.max_speed_mps)


def line_speed_limit_mps(fleet_kinds: Iterable[str]) -> float:
    """The fastest a line can go: its slowest robot's limit."""
    return slowest_kind(fleet_kinds).max_speed_mps


MAX_SPEED_MPS = 5.0 * max(k.limits.u_max_mps for k in KINDS.values())
"""Plausibility bound on any speed on the wire: a few times the fastest kind's limit."""
MAX_TURN_RATE_RADPS = 5.0 * max(k.limits.omega_max_radps for k in KINDS.values())
"""Plausibility bound on any turn rate on the wire."""
