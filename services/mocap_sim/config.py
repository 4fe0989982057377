"""mocap_sim's own settings (the scenario and the common arguments come from the runner)."""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass


class MocapSimConfigError(ValueError):
    """A mocap_sim setting out of range."""


@dataclass(frozen=True, kw_only=True)
class MocapSimConfig:
    gui: bool = False
    lockstep_timeout_s: float = 2.0
    """Lockstep: how long (wall) to wait for a live agent's command before counting it lost."""
    startup_timeout_s: float = 30.0
    """How long (wall) to wait for the coordinator's and every agent's liveliness before tick 0."""
    settle_s: float = 0.2
    """Physics time run before tick 0 so the wheel and caster contacts settle."""

    def __post_init__(self) -> None:
        for name in ("lockstep_timeout_s", "startup_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise MocapSimConfigError(f"{name} must be finite and > 0, got {value!r}")
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0.0):
            raise MocapSimConfigError(f"settle_s must be finite and >= 0, got {self.settle_s!r}")

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> MocapSimConfig:
        return cls(
            gui=bool(ns.gui),
            lockstep_timeout_s=float(ns.lockstep_timeout_s),
            startup_timeout_s=float(ns.startup_timeout_s),
        )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = MocapSimConfig()
    parser.add_argument("--gui", action="store_true", help="open the PyBullet GUI")
    parser.add_argument(
        "--lockstep-timeout-s",
        type=float,
        default=defaults.lockstep_timeout_s,
        help="lockstep: wall seconds to wait for each live agent's command (default %(default)s)",
    )
    parser.add_argument(
        "--startup-timeout-s",
        type=float,
        default=defaults.startup_timeout_s,
        help="wall seconds to wait for the coordinator and agents before tick 0 "
        "(default %(default)s)",
    )
