"""Benchmark of the Laikago's locomotion controller in mocap_sim's own world (prints tables).

``python -m services.bench.locomotion [--physics-hz 1000] [--quick]``

1. Velocity tracking: for each commanded twist (u*, w*), one Laikago in a World, driven through its
   firmware exactly as mocap_sim drives it (clipping off: the limits are what is being measured);
   the mean forward speed along the heading and the mean yaw rate over the last seconds of the run,
   their errors, the lowest trunk height, and whether it fell.
2. Limits: jumps between the corners of the (u, w) limit box (LAIKAGO_LIMITS, and a wider one).
3. Step response: the time the forward speed takes to reach 63 % and 90 % of a 0.3 m/s step (the
   actuator lag the tracking law sees).
4. Simulation speed: the real-time factor (sim seconds per wall second) of a world with 1 and with 3
   trotting Laikagos. Wall time depends on the machine and its load: read it as a ratio.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from conga.control import Limits
from conga.kinds import LAIKAGO
from services.simulation.laikago import Laikago, LaikagoSpec, firmware_for
from services.simulation.world import World

_WIDE = Limits(u_max_mps=5.0, omega_max_radps=10.0)
_SETTLE_S = 0.2  # mocap_sim's settle period before tick 0
_TICK_S = 1.0 / 120.0


@dataclass(frozen=True, kw_only=True)
class Tracking:
    u_cmd_mps: float
    omega_cmd_radps: float
    u_mps: float
    omega_radps: float
    min_height_m: float
    fell: bool


Schedule = Callable[[float], tuple[float, float]]


def drive(
    twists: Sequence[tuple[float, float] | Schedule],
    *,
    duration_s: float,
    physics_hz: float,
    spec: LaikagoSpec | None = None,
    start_s: float = 1.0,
    spacing_m: float = 2.0,
) -> tuple[list[Laikago], np.ndarray, float]:
    """Laikagos side by side, each commanded its twist from ``start_s``; samples of robot 0.

    Returns the bodies, robot 0's samples (t, x, y, yaw, height, v, omega) per tick, and the wall
    time of the ticked part.
    """
    with World(dt_s=1.0 / physics_hz) as world:
        bodies, firmwares = [], []
        for i in range(len(twists)):
            body = Laikago(f"d{i}", world.client_id, 0.0, spacing_m * i, 0.0, dt_s=world.dt_s)
            world.add(body)
            bodies.append(body)
            firmwares.append(firmware_for(spec or body.spec, _WIDE))
        world.step(round(_SETTLE_S * physics_hz))
        rows = []
        started = time.perf_counter()
        k = 0
        while k * _TICK_S < duration_s:
            now_s = k * _TICK_S
            for body, fw, twist in zip(bodies, firmwares, twists, strict=True):
                if now_s < start_s:
                    fw.command(0.0, 0.0, now_s)
                else:
                    fw.command(*(twist(now_s - start_s) if callable(twist) else twist), now_s)
                body.set_wheel_targets(*fw.wheel_targets(now_s))
            steps = round((k + 1) * _TICK_S * physics_hz) - round(k * _TICK_S * physics_hz)
            world.step(steps)
            b = bodies[0]
            x, y, yaw = b.truth()
            rows.append((now_s + _TICK_S, x, y, yaw, b.body_height_m, *b.truth_twist()))
            k += 1
        wall_s = time.perf_counter() - started
        return bodies, np.array(rows), wall_s


def tracking(u_mps: float, omega_radps: float, *, physics_hz: float, duration_s: float) -> Tracking:
    bodies, a, _ = drive([(u_mps, omega_radps)], duration_s=duration_s, physics_hz=physics_hz)
    window = a[:, 0] >= duration_s - 3.0
    yaw = np.unwrap(a[window, 3])
    t = a[window, 0]
    return Tracking(
        u_cmd_mps=u_mps,
        omega_cmd_radps=omega_radps,
        u_mps=float(np.mean(a[window, 5])),
        omega_radps=float((yaw[-1] - yaw[0]) / (t[-1] - t[0])),
        min_height_m=float(a[:, 4].min()),
        fell=bodies[0].fallen,
    )


def step_response(*, physics_hz: float, u_mps: float = 0.3) -> tuple[float, float]:
    start_s = 1.0
    _, a, _ = drive([(u_mps, 0.0)], duration_s=4.0, physics_hz=physics_hz, start_s=start_s)
    # The trunk's speed oscillates with the gait (0.3 s half cycle): average over one cycle.
    kernel = max(1, round(0.3 / _TICK_S))
    v = np.convolve(a[:, 5], np.ones(kernel) / kernel, mode="same")
    t = a[:, 0]

    def reach(fraction: float) -> float:
        after = (t >= start_s) & (v >= fraction * u_mps)
        return float(t[after][0] - start_s) if after.any() else math.nan

    return reach(0.63), reach(0.9)


def stress(u_max_mps: float, omega_max_radps: float, *, physics_hz: float) -> tuple[bool, float]:
    """Jump between the corners of the (u, w) limit box every 0.75 s for 9 s (the ramp applies).

    Returns (fell, lowest trunk height). The tracking law can ask for any of these in turn.
    """
    corners = [(1, 1), (-1, -1), (1, -1), (0, 1), (-1, 1), (1, 0), (0, -1), (1, 1), (-1, 0)]
    corners += [(0, 0), (1, -1), (-1, -1)]

    def schedule(t_s: float) -> tuple[float, float]:
        cu, cw = corners[min(int(t_s / 0.75), len(corners) - 1)]
        return (cu * u_max_mps, cw * omega_max_radps)

    bodies, a, _ = drive([schedule], duration_s=10.0, physics_hz=physics_hz)
    return bodies[0].fallen, float(a[:, 4].min())


def speed(n: int, *, physics_hz: float, duration_s: float) -> float:
    _, _, wall_s = drive([(0.3, 0.0)] * n, duration_s=duration_s, physics_hz=physics_hz)
    return duration_s / wall_s


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--physics-hz", type=float, default=1000.0)
    ap.add_argument("--duration-s", type=float, default=7.0)
    ap.add_argument("--quick", action="store_true", help="a few twists only")
    ap.add_argument("--skip-tracking", action="store_true")
    ns = ap.parse_args(argv)
    hz, dur = ns.physics_hz, ns.duration_s
    if ns.quick:
        grid = [(0.0, 0.0), (0.3, 0.0), (0.0, 1.0), (0.3, 0.6)]
    else:
        grid = [(u, 0.0) for u in (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)]
        grid += [(0.0, w) for w in (0.3, 0.6, 1.0, 1.5, 2.0)]
        grid += [(0.3, w) for w in (0.3, 0.6, 1.0)] + [(0.5, 1.0), (0.6, 1.5)]
    if not ns.skip_tracking:
        print(f"velocity tracking at {hz:.0f} Hz physics (mean over the last 3 s of {dur:.0f} s)")
        print("| u* m/s | w* rad/s | u m/s | u err m/s | w rad/s | w err % | min height m | fell |")
        print("|---|---|---|---|---|---|---|---|")
        for u, w in grid:
            r = tracking(u, w, physics_hz=hz, duration_s=dur)
            w_err = "-" if w == 0.0 else f"{100.0 * (r.omega_radps - w) / w:+.1f}"
            print(
                f"| {u:.2f} | {w:.2f} | {r.u_mps:.3f} | {r.u_mps - u:+.3f} | {r.omega_radps:.3f} "
                f"| {w_err} | {r.min_height_m:.3f} | {'FELL' if r.fell else 'no'} |",
                flush=True,
            )
    for u_max, w_max in ((LAIKAGO.limits.u_max_mps, LAIKAGO.limits.omega_max_radps), (1.5, 3.0)):
        fell, low = stress(u_max, w_max, physics_hz=hz)
        print(
            f"limit-box corners every 0.75 s, |u| <= {u_max} m/s, |w| <= {w_max} rad/s: "
            f"{'FELL' if fell else 'stayed up'} (lowest trunk {low:.3f} m)",
            flush=True,
        )
    t63, t90 = step_response(physics_hz=hz)
    print(f"step 0 -> 0.3 m/s: 63 % after {t63:.2f} s, 90 % after {t90:.2f} s", flush=True)
    print("| Laikagos in one world | real-time factor |")
    print("|---|---|")
    for n in (1, 3):
        print(f"| {n} | {speed(n, physics_hz=hz, duration_s=4.0):.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
