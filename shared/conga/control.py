"""Unicycle tracking laws: ``(pose, reference, gains, limits) -> command``.

``paper``: the Ailon-style law of the paper, in a working frame rotated by ``frame_rad``::

    u = (u* cos th* - l3 e1) / cos(th* + e3)      w = w* - l2 e3 - l1 e2

with ``e = pose - reference`` expressed in that frame. The division is singular when the reference
heading nears +-90 deg in the working frame, so each robot keeps its own frame, a multiple of a step
angle chosen by :func:`select_frame` so that ``|th* - frame|`` stays below a switch angle. Angles are
wrapped before use (the paper's code breaks at the first 180 deg crossing).

``frenet``: the same law linearised at heading 0 but with errors in the reference's own frame
(along-track ``e_s``, cross-track ``e_n``, heading ``e_th``), Kanayama style, with no division::

    u = u* cos e_th - l3 e_s                      w = w* - l2 sin e_th - l1 e_n

At reference heading 0 both laws have the same linearisation, so the paper's gains carry over.

Per-kind gains (the paper's Table II) and limits are in :mod:`conga.kinds`.

Note the paper's gain naming: ``lambda3`` multiplies ``e1`` in ``u``; ``lambda1`` multiplies ``e2``
and ``lambda2`` multiplies ``e3`` in ``omega``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from conga.geometry import Pose2D, rotate, wrap

LawName = Literal["paper", "frenet"]


class ControlError(ValueError):
    """Bad gains, limits or law name."""


@dataclass(frozen=True, kw_only=True)
class Gains:
    lambda1: float
    lambda2: float
    lambda3: float

    def __post_init__(self) -> None:
        for name in ("lambda1", "lambda2", "lambda3"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ControlError(f"gain {name} must be positive and finite, got {v}")


@dataclass(frozen=True, kw_only=True)
class Limits:
    """Velocity limits; with ``wheel_separation_m`` also the differential-drive wheel-speed diamond."""

    u_max_mps: float
    omega_max_radps: float
    wheel_separation_m: float | None = None
    allow_reverse: bool = True

    def __post_init__(self) -> None:
        for name in ("u_max_mps", "omega_max_radps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ControlError(f"limit {name} must be positive and finite, got {v}")
        if self.wheel_separation_m is not None and not self.wheel_separation_m > 0:
            raise ControlError(
                f"wheel_separation_m must be positive, got {self.wheel_separation_m}"
            )


@dataclass(frozen=True, kw_only=True)
class RefState:
    x_m: float
    y_m: float
    theta_rad: float
    u_mps: float
    omega_radps: float


@dataclass(frozen=True, kw_only=True)
class Command:
    u_mps: float
    omega_radps: float


ZERO = Command(u_mps=0.0, omega_radps=0.0)


@dataclass(frozen=True, kw_only=True)
class LawOutput:
    requested: Command
    sent: Command
    saturated: bool
    e1: float
    e2: float
    e3: float
    frame_rad: float


def saturate(cmd: Command, limits: Limits) -> tuple[Command, bool]:
    """Scale ``(u, omega)`` together into the limits, so the commanded curvature is kept."""
    u, w = cmd.u_mps, cmd.omega_radps
    if not (math.isfinite(u) and math.isfinite(w)):
        return ZERO, True
    if not limits.allow_reverse and u < 0:
        u = 0.0
    scale = 1.0
    if abs(u) > limits.u_max_mps:
        scale = min(scale, limits.u_max_mps / abs(u))
    if abs(w) > limits.omega_max_radps:
        scale = min(scale, limits.omega_max_radps / abs(w))
    if limits.wheel_separation_m is not None:
        wheel = abs(u) + abs(w) * 0.5 * limits.wheel_separation_m
        if wheel > limits.u_max_mps:
            scale = min(scale, limits.u_max_mps / wheel)
    clipped = scale < 1.0 or u != cmd.u_mps
    return Command(u_mps=u * scale, omega_radps=w * scale), clipped


def select_frame(
    theta_ref_rad: float,
    current_frame_rad: float,
    *,
    step_rad: float = math.pi / 4,
    switch_rad: float = math.pi / 3,
) -> float:
    """Working-frame angle for the paper law: keep ``|wrap(th* - frame)| <= switch_rad``.

    The frame only changes when the reference heading leaves the band (hysteresis), and then jumps to
    the multiple of ``step_rad`` nearest the reference heading.
    """
    if not (0 < step_rad <= switch_rad < math.pi / 2):
        raise ControlError(
            f"need 0 < step_rad <= switch_rad < pi/2, got step {step_rad}, switch {switch_rad}"
        )
    if abs(wrap(theta_ref_rad - current_frame_rad)) <= switch_rad:
        return current_frame_rad
    return wrap(step_rad * round(wrap(theta_ref_rad) / step_rad))


def paper_law(
    pose: Pose2D, ref: RefState, gains: Gains, limits: Limits, *, frame_rad: float = 0.0
) -> LawOutput:
    ex, ey = rotate(pose.x_m - ref.x_m, pose.y_m - ref.y_m, -frame_rad)
    th_ref = wrap(ref.theta_rad - frame_rad)
    e3 = wrap(pose.theta_rad - ref.theta_rad)
    denom = math.cos(th_ref + e3)
    numer = ref.u_mps * math.cos(th_ref) - gains.lambda3 * ex
    # At the singularity the law asks for an unbounded speed; saturation bounds it.
    u = numer / denom if abs(denom) > 1e-9 else math.copysign(1e9, numer)
    w = ref.omega_radps - gains.lambda2 * e3 - gains.lambda1 * ey
    return _output(Command(u_mps=u, omega_radps=w), limits, ex, ey, e3, frame_rad)


def frenet_law(
    pose: Pose2D, ref: RefState, gains: Gains, limits: Limits, *, frame_rad: float = 0.0
) -> LawOutput:
    del frame_rad  # the reference's own frame is used; accepted so both laws share one signature
    c, s = math.cos(ref.theta_rad), math.sin(ref.theta_rad)
    dx, dy = pose.x_m - ref.x_m, pose.y_m - ref.y_m
    e_s = c * dx + s * dy
    e_n = -s * dx + c * dy
    e_th = wrap(pose.theta_rad - ref.theta_rad)
    u = ref.u_mps * math.cos(e_th) - gains.lambda3 * e_s
    w = ref.omega_radps - gains.lambda2 * math.sin(e_th) - gains.lambda1 * e_n
    return _output(Command(u_mps=u, omega_radps=w), limits, e_s, e_n, e_th, ref.theta_rad)


def _output(
    requested: Command, limits: Limits, e1: float, e2: float, e3: float, frame: float
) -> LawOutput:
    sent, saturated = saturate(requested, limits)
    return LawOutput(
        requested=requested, sent=sent, saturated=saturated, e1=e1, e2=e2, e3=e3, frame_rad=frame
    )


Law = Callable[..., LawOutput]
LAWS: dict[str, Law] = {"paper": paper_law, "frenet": frenet_law}


def get_law(name: str) -> Law:
    try:
        return LAWS[name]
    except KeyError:
        raise ControlError(f"unknown law {name!r}; known: {', '.join(sorted(LAWS))}") from None
