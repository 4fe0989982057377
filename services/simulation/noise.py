"""The localisation model of the mocap simulator: noise, outliers, dropouts and latency, in sim time.

Pure and seeded: numbers in, measurements out, no clock and no I/O. Each robot has its own numpy
Generator, seeded from ``[mocap] seed`` and a digest of the robot id (not its index), so adding,
removing or reordering robots leaves every other robot's noise unchanged. Every frame draws the
same variates whatever the probabilities are, so changing ``dropout_prob`` does not change the
noise on the frames that are kept.

Profiles only set defaults (see :mod:`conga.scenario`): ``optical`` is Gaussian noise, ``uwb``
adds outliers (a jump of ``outlier_min_m``..``outlier_max_m`` in a random direction with
``outlier_prob`` per frame). Any profile honours a non-zero ``outlier_prob``.

Latency is a whole number of ticks, ``L = round(latency / dt)`` (half up): the measurement of tick
``j`` is due at tick ``j + L``. Each robot's stream stays in order, so when an extra delay window
(a ``mocap_delay`` fault) ends, the frames it held back come out together, oldest first. The first
tick's measurement is due at once: the robots stand still before tick 0, so a mocap system that
was already running would have delivered that pose, and every consumer has a pose from tick 0 on.
"""

from __future__ import annotations

import hashlib
import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from conga.scenario import MocapSpec

NS_PER_S = 1_000_000_000


class NoiseError(ValueError):
    """A bad localisation-model parameter or a request about an unknown robot."""


@dataclass(frozen=True, kw_only=True)
class NoiseConfig:
    """Localisation model parameters (SI units; probabilities per frame)."""

    noise_std_m: float = 0.0
    noise_std_rad: float = 0.0
    latency_ms: float = 0.0
    dropout_prob: float = 0.0
    outlier_prob: float = 0.0
    outlier_min_m: float = 0.5
    outlier_max_m: float = 2.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("noise_std_m", "noise_std_rad", "latency_ms", "outlier_min_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise NoiseError(f"NoiseConfig.{name} must be finite and >= 0, got {value!r}")
        for name in ("dropout_prob", "outlier_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise NoiseError(f"NoiseConfig.{name} must be in [0, 1], got {value!r}")
        if not (math.isfinite(self.outlier_max_m) and self.outlier_max_m >= self.outlier_min_m):
            raise NoiseError(
                f"NoiseConfig.outlier_max_m must be >= outlier_min_m ({self.outlier_min_m}), "
                f"got {self.outlier_max_m!r}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise NoiseError(f"NoiseConfig.seed must be an int >= 0, got {self.seed!r}")

    @classmethod
    def from_spec(cls, spec: MocapSpec) -> NoiseConfig:
        """The model of a scenario's ``[mocap]`` table (profile defaults already applied)."""
        return cls(
            noise_std_m=spec.noise_std_m,
            noise_std_rad=spec.noise_std_rad,
            latency_ms=spec.latency_ms,
            dropout_prob=spec.dropout_prob,
            outlier_prob=spec.outlier_prob,
            seed=spec.seed,
        )


@dataclass(frozen=True, kw_only=True)
class Measurement:
    """One measured pose: taken at ``tick``, published at ``due_tick``."""

    robot_id: str
    tick: int
    due_tick: int
    x_m: float
    y_m: float
    theta_rad: float
    outlier: bool


def robot_rng(seed: int, robot_id: str) -> np.random.Generator:
    """The noise stream of one robot: depends on the seed and the id only."""
    digest = int.from_bytes(hashlib.sha256(robot_id.encode("utf-8")).digest()[:16], "big")
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(digest,)))


def latency_ticks(latency_ms: float, dt_ns: int) -> int:
    """Whole ticks of latency, rounded half up (10 ms at 50 Hz is 1 tick, not banker's 0)."""
    if not (math.isfinite(latency_ms) and latency_ms >= 0.0) or dt_ns <= 0:
        raise NoiseError(f"need latency_ms >= 0 and dt_ns > 0, got {latency_ms!r}, {dt_ns!r}")
    # The small epsilon absorbs float error, e.g. 0.01 s * 50 Hz = 0.49999999999999994.
    return math.floor(latency_ms * 1e6 / dt_ns + 0.5 + 1e-9)


def _wrap(angle_rad: float) -> float:
    wrapped = math.remainder(angle_rad, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


class MocapModel:
    """Turns ground truth per tick into the measurements due for publication at that tick."""

    def __init__(self, cfg: NoiseConfig, robot_ids: Iterable[str], *, dt_ns: int) -> None:
        if dt_ns <= 0:
            raise NoiseError(f"dt_ns must be > 0, got {dt_ns}")
        self._cfg = cfg
        self._dt_ns = dt_ns
        ids = tuple(robot_ids)
        if len(set(ids)) != len(ids):
            raise NoiseError(f"duplicate robot ids: {list(ids)}")
        self._rngs = {rid: robot_rng(cfg.seed, rid) for rid in ids}
        self._queues: dict[str, deque[Measurement]] = {rid: deque() for rid in ids}
        self._last_due: dict[str, int] = {}
        self._dropout_until_s: dict[str, float] = {}
        self._extra_ms = 0.0
        self._extra_until_s = 0.0
        self._first_tick: int | None = None
        self._frames: deque[tuple[int, int]] = deque()  # (tick measured, tick due)
        self._last_frame_due: int | None = None
        self.frames_due: list[int] = []
        """The ticks whose frames came out at the last step (a frame whose every body dropped
        out still comes out: it says so)."""

    @property
    def config(self) -> NoiseConfig:
        return self._cfg

    @property
    def robot_ids(self) -> tuple[str, ...]:
        return tuple(self._rngs)

    def base_latency_ticks(self) -> int:
        return latency_ticks(self._cfg.latency_ms, self._dt_ns)

    def latency_ticks_at(self, tick: int) -> int:
        """Latency in ticks for a frame measured at ``tick`` (including any extra delay)."""
        extra = self._extra_ms if self._t_s(tick) < self._extra_until_s else 0.0
        return latency_ticks(self._cfg.latency_ms + extra, self._dt_ns)

    def set_dropout(self, robot_id: str, until_s: float) -> None:
        """Drop every frame of ``robot_id`` measured before sim time ``until_s``."""
        self._check_robot(robot_id)
        if not math.isfinite(until_s):
            raise NoiseError(f"until_s must be finite, got {until_s!r}")
        self._dropout_until_s[robot_id] = until_s

    def set_extra_delay(self, delay_ms: float, until_s: float) -> None:
        """Add ``delay_ms`` to the latency of frames measured before sim time ``until_s``."""
        if not (math.isfinite(delay_ms) and delay_ms >= 0.0 and math.isfinite(until_s)):
            raise NoiseError(f"need delay_ms >= 0 and a finite until_s, got {delay_ms}, {until_s}")
        self._extra_ms = delay_ms
        self._extra_until_s = until_s

    def dropped_out(self, robot_id: str, tick: int) -> bool:
        """Whether a forced dropout window covers ``tick`` for this robot."""
        return self._t_s(tick) < self._dropout_until_s.get(robot_id, -math.inf)

    def pending(self, robot_id: str) -> int:
        """Frames measured but not yet due."""
        self._check_robot(robot_id)
        return len(self._queues[robot_id])

    def step(
        self, tick: int, truths: Mapping[str, tuple[float, float, float]]
    ) -> list[Measurement]:
        """Measure each robot in ``truths`` at ``tick``; return every frame now due, in order.

        Call once per tick with increasing ticks. Robots missing from ``truths`` are not measured
        (their delayed frames still come out).
        """
        if self._first_tick is None:
            self._first_tick = tick
        frame_due = tick if tick == self._first_tick else tick + self.latency_ticks_at(tick)
        if self._last_frame_due is not None:
            frame_due = max(frame_due, self._last_frame_due)
        self._last_frame_due = frame_due
        self._frames.append((tick, frame_due))
        self.frames_due = []
        while self._frames and self._frames[0][1] <= tick:
            self.frames_due.append(self._frames.popleft()[0])
        for rid, pose in truths.items():
            self._check_robot(rid)
            frame = self._measure(rid, tick, pose)
            if frame is not None:
                self._queues[rid].append(frame)
        due: list[Measurement] = []
        for queue in self._queues.values():
            while queue and queue[0].due_tick <= tick:
                due.append(queue.popleft())
        return due

    def _measure(
        self, rid: str, tick: int, truth: tuple[float, float, float]
    ) -> Measurement | None:
        cfg = self._cfg
        rng = self._rngs[rid]
        # Always the same draws per frame, so the streams do not depend on the probabilities.
        z = rng.standard_normal(3)
        u_drop, u_outlier, u_radius, u_angle = rng.random(4)
        if u_drop < cfg.dropout_prob or self.dropped_out(rid, tick):
            return None
        x = truth[0] + cfg.noise_std_m * float(z[0])
        y = truth[1] + cfg.noise_std_m * float(z[1])
        theta = _wrap(truth[2] + cfg.noise_std_rad * float(z[2]))
        outlier = bool(u_outlier < cfg.outlier_prob)
        if outlier:
            radius = cfg.outlier_min_m + (cfg.outlier_max_m - cfg.outlier_min_m) * float(u_radius)
            angle = 2.0 * math.pi * float(u_angle)
            x += radius * math.cos(angle)
            y += radius * math.sin(angle)
        if tick == self._first_tick:
            due_tick = tick
        else:
            due_tick = max(tick + self.latency_ticks_at(tick), self._last_due.get(rid, tick))
        self._last_due[rid] = due_tick
        return Measurement(
            robot_id=rid,
            tick=tick,
            due_tick=due_tick,
            x_m=x,
            y_m=y,
            theta_rad=theta,
            outlier=outlier,
        )

    def _t_s(self, tick: int) -> float:
        return tick * self._dt_ns / NS_PER_S

    def _check_robot(self, robot_id: str) -> None:
        if robot_id not in self._rngs:
            raise NoiseError(f"robot {robot_id!r} is not measured; known: {', '.join(self._rngs)}")
