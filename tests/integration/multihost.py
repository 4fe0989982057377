"""What the multi-host test measures, out of its run: wall times put on the fleet's clock,
service log lines by time, tracking errors per window, and the figures table."""

from __future__ import annotations

import datetime as dt
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.report.extract import normalised, robot_series
from services.telemetry import read_recording

_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")
_ZENOH_STAMP = re.compile(r"(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d+)Z")


def zenoh_log_times(path: Path, text: str) -> list[float]:
    """UNIX times of zenoh's own log lines (UTC, ISO stamps) containing ``text``."""
    out = []
    for line in path.read_text(errors="replace").splitlines():
        m = _ZENOH_STAMP.search(line)
        if m and text in line:
            stamp = dt.datetime.fromisoformat(m.group(1)[:26]).replace(tzinfo=dt.UTC)
            out.append(stamp.timestamp())
    return out


def log_times(path: Path, text: str) -> list[float]:
    """UNIX times of the log lines containing ``text`` (the services' local-time stamps)."""
    out = []
    for line in path.read_text(errors="replace").splitlines():
        m = _STAMP.match(line)
        if m and text in line:
            out.append(dt.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp())
    return out


def first_after(times: list[float], t0: float) -> float | None:
    later = [t for t in times if t >= t0]
    return min(later) - t0 if later else None


def lines_between(path: Path, t0: float, t1: float, words: tuple[str, ...]) -> list[str]:
    """Log lines stamped in [t0, t1] that contain any of ``words``."""
    out = []
    for line in path.read_text(errors="replace").splitlines():
        m = _STAMP.match(line)
        if not m or not any(w in line for w in words):
            continue
        t = dt.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
        if t0 <= t <= t1:
            out.append(line)
    return out


def rosters(path: Path) -> list[tuple[float, dict[str, Any]]]:
    """(UNIX time, roster change) of every roster event the coordinator logged."""
    out = []
    for line in path.read_text(errors="replace").splitlines():
        m = _STAMP.match(line)
        if m and " roster: {" in line:
            t = dt.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
            out.append((t, json.loads(line.split(" roster: ", 1)[1])))
    return out


def whole_after(path: Path, t0: float, order: list[str]) -> float | None:
    """When the line was ``order`` again, everyone settled (no one joining), after ``t0``."""
    for t, change in rosters(path):
        settled = all(change["states"].get(r) in ("leader", "follower") for r in order)
        if t > t0 and change["order"] == order and settled:
            return t
    return None


@dataclass
class Clock:
    """Wall time -> the fleet's clock (frame stamps, s), from the observer's (stamp, wall) pairs."""

    wall_s: np.ndarray
    stamp_s: np.ndarray

    @classmethod
    def of(cls, observed: dict[str, Any]) -> Clock:
        pairs = np.array(observed["frames"], dtype=float)
        return cls(wall_s=pairs[:, 1] * 1e-9, stamp_s=pairs[:, 0] * 1e-9)

    def at(self, wall_s: float) -> float:
        return float(np.interp(wall_s, self.wall_s, self.stamp_s))


@dataclass
class Tracking:
    """Per robot, position errors against the coordinator's references (the report's series)."""

    series: dict[str, Any]

    @classmethod
    def of(cls, run_dir: Path, robot_ids: tuple[str, ...]) -> Tracking:
        rec = normalised(read_recording(run_dir / "recording.rrd"))
        return cls(series={rid: robot_series(rec, rid) for rid in robot_ids})

    def window(self, t0: float, t1: float, robots: tuple[str, ...] | None = None) -> dict[str, Any]:
        """RMS and max position error (m) of each robot in [t0, t1] of the fleet's clock."""
        out = {}
        for rid, s in self.series.items():
            if robots is not None and rid not in robots:
                continue
            m = (s.t_s >= t0) & (s.t_s <= t1)
            e = s.pos_err[m]
            out[rid] = {
                "n": int(m.sum()),
                "rms_m": float(np.sqrt(np.mean(e**2))) if len(e) else None,
                "max_m": float(e.max()) if len(e) else None,
            }
        return out

    def standstill_after(self, rid: str, t0: float, speed_mps: float = 0.01) -> float | None:
        """Seconds after ``t0`` until the robot's true speed stays under ``speed_mps`` (0.2 s)."""
        s = self.series[rid]
        t, xy = s.t_s, s.truth[:, :2]
        v = np.hypot(*np.diff(xy, axis=0).T) / np.maximum(np.diff(t), 1e-6)
        tv = t[1:]
        for i in np.flatnonzero(tv >= t0):
            still = (tv >= tv[i]) & (tv <= tv[i] + 0.2)
            if still.sum() > 3 and bool(np.all(v[still] < speed_mps)):
                return float(tv[i] - t0)
        return None


@dataclass
class Figures:
    rows: list[tuple[str, str]] = field(default_factory=list)

    def add(self, what: str, value: object) -> None:
        self.rows.append((what, value if isinstance(value, str) else json.dumps(value)))

    def table(self) -> str:
        width = max(len(w) for w, _ in self.rows)
        return "\n".join(f"{w:<{width}}  {v}" for w, v in self.rows)


def cm(value: float | None) -> str:
    return "n/a" if value is None else f"{value * 100:.2f} cm"


def ms(value: float | None) -> str:
    return "n/a" if value is None else f"{value * 1e3:.0f} ms"
