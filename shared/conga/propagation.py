"""Reference propagation: where on the path each robot should be, from where the robots *are*.

The paper's core idea: follower references move with the leader's **measured** displacement along the
path, not with time. Per step, for a fleet ordered leader first:

* the leader's reference advances at ``V_cmd`` with anti-windup: it does not advance past
  ``lead_max_m`` ahead of the leader's measured ``s`` (without it a stalled leader surges after the
  stall); with ``lead_waits`` a reference that is already further ahead (a follower just promoted)
  waits instead of jumping back;
* follower ``i``'s reference is ``s_leader_measured - offset_i``; the offset slews at a bounded rate
  towards ``i * spacing`` (so a re-ordered fleet moves to its new spacing without a jump), never to
  less than ``spacing`` behind the offset of the robot ahead, and a predecessor guard keeps it at
  least ``d_min_m`` behind the measured ``s`` of the robot ahead;
* the reference speed ``u*`` is the filtered rate of the reference itself: the leader's measured speed
  for an unguarded follower (not ``V_cmd``: feeding ``V_cmd`` forward parks followers ``u*/lambda3``
  too close), the predecessor's for a guarded one, ``V_cmd`` for the leader;
* ``omega* = u* * kappa(s)`` with **signed** curvature (the paper prints an absolute value; a typo);
* optional external caps (``caps_m``: an obstacle ahead, see :mod:`conga.detour`) bound a robot's
  reference like the predecessor guard does, the leader's included; a capped follower's offset
  grows with its held reference, so lifting the cap is not a jump.

Membership changes go through :func:`reorder` (no jump); a path re-based by a spliced detour goes
through :func:`shifted` (the robots beyond the splice keep their places).

``mode="time"`` is the baseline the paper's own code runs: every reference advances at ``V_cmd`` in
time, whatever the robots do. Same interface, so benchmarks can compare the two.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from conga.path import Path

Mode = Literal["spatial", "time"]
MODES: tuple[Mode, ...] = ("spatial", "time")


class PropagationError(ValueError):
    """Inputs to reference propagation are inconsistent (unknown robot, bad number, ...)."""


@dataclass(frozen=True, kw_only=True)
class PropagationConfig:
    spacing_m: float
    mode: Mode = "spatial"
    lead_max_m: float = 0.05
    d_min_m: float | None = None  # default: 0.7 * spacing
    speed_tau_s: float = 0.1
    spacing_rate_mps: float = 0.1
    # The guard caps the *reference* this much further back than d_min, so a robot that tracks its
    # reference with centimetre errors still never comes closer than d_min.
    guard_margin_m: float = 0.02
    # A leader reference already more than lead_max ahead of the leader waits instead of being
    # pulled back to it (a promoted follower may lag its reference): no jump. Off by default.
    lead_waits: bool = False

    def __post_init__(self) -> None:
        _positive("spacing_m", self.spacing_m)
        if self.mode not in MODES:
            raise PropagationError(f"mode must be one of {MODES}, got {self.mode!r}")
        _positive("lead_max_m", self.lead_max_m)
        _positive("speed_tau_s", self.speed_tau_s)
        _positive("spacing_rate_mps", self.spacing_rate_mps)
        if not (np.isfinite(self.guard_margin_m) and self.guard_margin_m >= 0):
            raise PropagationError(f"guard_margin_m must be >= 0, got {self.guard_margin_m}")
        if self.d_min_m is not None:
            _positive("d_min_m", self.d_min_m)
            if self.d_min_m >= self.spacing_m:
                raise PropagationError(
                    f"d_min_m ({self.d_min_m}) must be below spacing_m ({self.spacing_m})"
                )

    @property
    def guard_m(self) -> float:
        return 0.7 * self.spacing_m if self.d_min_m is None else self.d_min_m


@dataclass(frozen=True, kw_only=True)
class RobotReference:
    """The state a robot should be in now (a virtual unicycle on the path)."""

    robot_id: str
    index: int
    s_m: float
    x_m: float
    y_m: float
    theta_rad: float
    kappa_per_m: float
    u_mps: float
    omega_radps: float
    guarded: bool


@dataclass(frozen=True, kw_only=True)
class PropagationState:
    order: tuple[str, ...]
    s_ref_m: tuple[float, ...]
    offset_m: tuple[float, ...]
    u_ref_mps: tuple[float, ...]


def initial_state(
    order: Sequence[str], s_leader_m: float, cfg: PropagationConfig
) -> PropagationState:
    """References at fixed arc-length intervals behind the leader (the paper's initial configuration)."""
    ids = _check_order(order)
    offsets = tuple(i * cfg.spacing_m for i in range(len(ids)))
    return PropagationState(
        order=ids,
        s_ref_m=tuple(s_leader_m - o for o in offsets),
        offset_m=offsets,
        u_ref_mps=tuple(0.0 for _ in ids),
    )


def reorder(
    state: PropagationState, order: Sequence[str], s_measured: Mapping[str, float]
) -> PropagationState:
    """A new fleet order (promotion, loss, rejoin) without a jump in any reference.

    Each robot that stays keeps its reference; its offset behind the new leader's measured ``s``
    starts where it is and then slews to ``index * spacing``.
    """
    ids = _check_order(order)
    if not ids:
        return PropagationState(order=(), s_ref_m=(), offset_m=(), u_ref_mps=())
    old = dict(zip(state.order, zip(state.s_ref_m, state.u_ref_mps, strict=True), strict=True))
    lead_s = _measured(s_measured, ids[0])
    s_ref, offsets, speeds = [], [], []
    for rid in ids:
        s_prev, u_prev = old.get(rid, (_measured(s_measured, rid), 0.0))
        s_ref.append(s_prev)
        offsets.append(lead_s - s_prev)
        speeds.append(u_prev)
    offsets[0] = 0.0
    return PropagationState(
        order=ids, s_ref_m=tuple(s_ref), offset_m=tuple(offsets), u_ref_mps=tuple(speeds)
    )


def propagate(
    state: PropagationState,
    path: Path,
    s_measured: Mapping[str, float],
    *,
    v_cmd_mps: float,
    dt_s: float,
    cfg: PropagationConfig,
    caps_m: Mapping[str, float] | None = None,
    offset_targets_m: Mapping[str, float] | None = None,
) -> tuple[PropagationState, list[RobotReference]]:
    """Advance every reference by one step of ``dt_s``; returns the new state and the references.

    ``caps_m`` maps robot ids to an upper bound on their reference ``s`` this step (spatial mode);
    a capped robot is reported ``guarded`` and does not feed its old speed forward.
    ``offset_targets_m`` overrides the offset a robot slews to (default ``index * spacing``).
    """
    _positive("dt_s", dt_s)
    if not np.isfinite(v_cmd_mps) or v_cmd_mps < 0:
        raise PropagationError(f"v_cmd_mps must be finite and >= 0, got {v_cmd_mps}")
    if not state.order:
        return state, []
    meas = [_measured(s_measured, rid) for rid in state.order]
    n = len(state.order)
    s_new = np.empty(n)
    offsets = np.array(state.offset_m, dtype=float)
    guarded = np.zeros(n, dtype=bool)
    advance = v_cmd_mps * dt_s
    if cfg.mode == "time":
        s_new[:] = np.asarray(state.s_ref_m) + advance
    else:
        s_lead = state.s_ref_m[0]
        cap_lead = meas[0] + cfg.lead_max_m
        s_new[0] = min(s_lead + advance, max(cap_lead, s_lead) if cfg.lead_waits else cap_lead)
        targets = np.arange(n) * cfg.spacing_m
        if offset_targets_m:
            for i, rid in enumerate(state.order):
                targets[i] = offset_targets_m.get(rid, targets[i])
        step = cfg.spacing_rate_mps * dt_s
        old_offsets = offsets
        offsets = offsets + np.clip(targets - offsets, -step, step)
        offsets[0] = 0.0
        for i in range(2, n):
            # Closing up never brings a robot nearer than the spacing to one ahead that is still
            # closing itself (more slowly: in a bend); the two close up one after the other.
            offsets[i] = max(offsets[i], min(old_offsets[i], offsets[i - 1] + cfg.spacing_m))
        for i in range(1, n):
            s_i = meas[0] - offsets[i]
            cap = meas[i - 1] - cfg.guard_m - cfg.guard_margin_m
            guarded[i] = cap < s_i
            s_new[i] = min(s_i, cap)
        for i, rid in enumerate(state.order if caps_m else ()):
            extra = caps_m.get(rid) if caps_m else None
            if extra is not None and extra < s_new[i]:
                s_new[i] = float(extra)
                guarded[i] = True
                if i > 0:
                    # The offset stays where the capped reference is: when the cap goes (a
                    # detour spliced) the reference slews back instead of jumping to its place.
                    offsets[i] = max(offsets[i], meas[0] - s_new[i])
    s_new = path.clip_s(s_new)

    alpha = 1.0 - np.exp(-dt_s / cfg.speed_tau_s)
    if cfg.mode == "time":
        u_ref = np.full(n, v_cmd_mps)
    else:
        rate = (s_new - np.asarray(state.s_ref_m)) / dt_s
        u_ref = np.asarray(state.u_ref_mps) + alpha * (rate - np.asarray(state.u_ref_mps))
        # A guard that just caught its reference must not feed the old speed forward: the filter's
        # lag would carry the follower past the guard into the robot ahead.
        u_ref[guarded] = np.minimum(u_ref[guarded], np.maximum(rate[guarded], 0.0))
        u_ref[0] = max(rate[0], 0.0) if guarded[0] else rate[0]
    s_list = [float(v) for v in s_new]
    u_list = [float(v) for v in u_ref]
    refs = [
        RobotReference(
            robot_id=rid,
            index=i,
            s_m=s_list[i],
            x_m=x,
            y_m=y,
            theta_rad=theta,
            kappa_per_m=kappa,
            u_mps=u_list[i],
            omega_radps=u_list[i] * kappa,
            guarded=bool(guarded[i]),
        )
        for i, (rid, (x, y, theta, kappa)) in enumerate(
            zip(state.order, path.evaluate_few(s_list), strict=True)
        )
    ]
    new_state = replace(
        state,
        s_ref_m=tuple(s_list),
        offset_m=tuple(float(v) for v in offsets),
        u_ref_mps=tuple(u_list),
    )
    return new_state, refs


def shifted(state: PropagationState, s_from_m: float, shift_m: float) -> PropagationState:
    """The state on a path whose part beyond ``s_from_m`` moved by ``shift_m`` in arc length.

    A spliced detour re-bases everything after it: a robot whose reference lies at or beyond
    ``s_from_m`` keeps its place at ``s + shift_m``. Offsets (behind the leader's measured s)
    change by the shift when the leader and the robot are on different sides of the splice, so no
    reference jumps on the ground.
    """
    if not np.isfinite(shift_m) or not np.isfinite(s_from_m):
        raise PropagationError(f"shift must be finite, got s_from={s_from_m}, shift={shift_m}")
    if not state.order:
        return state
    ahead = [s >= s_from_m for s in state.s_ref_m]
    lead = float(ahead[0])
    return replace(
        state,
        s_ref_m=tuple(s + shift_m if a else s for s, a in zip(state.s_ref_m, ahead, strict=True)),
        offset_m=tuple(
            o + shift_m * (lead - float(a)) for o, a in zip(state.offset_m, ahead, strict=True)
        ),
    )


def _check_order(order: Sequence[str]) -> tuple[str, ...]:
    ids = tuple(order)
    if len(set(ids)) != len(ids):
        raise PropagationError(f"fleet order has duplicate robot ids: {list(ids)}")
    return ids


def _measured(s_measured: Mapping[str, float], robot_id: str) -> float:
    try:
        value = float(s_measured[robot_id])
    except KeyError:
        known = ", ".join(sorted(s_measured)) or "none"
        raise PropagationError(f"no measured s for robot {robot_id!r}; have: {known}") from None
    if not np.isfinite(value):
        raise PropagationError(f"measured s for robot {robot_id!r} is not finite: {value}")
    return value


def _positive(name: str, value: float) -> None:
    if not (np.isfinite(value) and value > 0):
        raise PropagationError(f"{name} must be positive and finite, got {value}")
