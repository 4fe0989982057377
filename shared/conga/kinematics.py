"""Unicycle kinematics and a first-order actuator, for closed-loop tests and the in-process sim."""

from __future__ import annotations

import math

from conga.control import Command
from conga.geometry import Pose2D, wrap


def unicycle_step(pose: Pose2D, cmd: Command, dt_s: float) -> Pose2D:
    """Exact integration of the unicycle over ``dt_s`` with constant ``(u, omega)``."""
    u, w = cmd.u_mps, cmd.omega_radps
    th = pose.theta_rad
    if abs(w * dt_s) < 1e-9:
        dx = u * dt_s * math.cos(th + 0.5 * w * dt_s)
        dy = u * dt_s * math.sin(th + 0.5 * w * dt_s)
    else:
        dx = u / w * (math.sin(th + w * dt_s) - math.sin(th))
        dy = -u / w * (math.cos(th + w * dt_s) - math.cos(th))
    return Pose2D(x_m=pose.x_m + dx, y_m=pose.y_m + dy, theta_rad=wrap(th + w * dt_s))


def lag_step(actual: Command, target: Command, tau_s: float, dt_s: float) -> Command:
    """First-order actuator lag (a quadruped's body velocity follows its command with ``tau_s``)."""
    if tau_s <= 0:
        return target
    a = 1.0 - math.exp(-dt_s / tau_s)
    return Command(
        u_mps=actual.u_mps + a * (target.u_mps - actual.u_mps),
        omega_radps=actual.omega_radps + a * (target.omega_radps - actual.omega_radps),
    )
