"""Checks for TOML tables (scenario and site files): each raises ScenarioError naming the table,
the key and the bad value, so a person can fix the file."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


class ScenarioError(ValueError):
    """A scenario (or site) file that cannot be run as written."""


def table(data: Mapping[str, Any], key: str, *, required: bool = False) -> Mapping[str, Any]:
    if key not in data:
        if required:
            raise ScenarioError(f"[{key}]: this table is required")
        return {}
    t = data[key]
    if not isinstance(t, dict):
        raise ScenarioError(f"[{key}]: must be a table, got {t!r}")
    return t


def keys(where: str, t: Mapping[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(t) - allowed)
    if unknown:
        raise ScenarioError(
            f"{where}: unknown key {unknown[0]!r}; allowed: {', '.join(sorted(allowed))}"
        )


def num(
    where: str,
    t: Mapping[str, Any],
    key: str,
    *,
    required: bool = False,
    default: Any = 0.0,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> Any:
    if key not in t:
        if required:
            raise ScenarioError(f"{where} {key}: required")
        return default
    v = t[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ScenarioError(f"{where} {key}: must be a finite number, got {v!r}")
    v = float(v)
    for ok, text in (
        (gt is None or v > gt, f"> {gt}"),
        (ge is None or v >= ge, f">= {ge}"),
        (lt is None or v < lt, f"< {lt}"),
        (le is None or v <= le, f"<= {le}"),
    ):
        if not ok:
            raise ScenarioError(f"{where} {key}: must be {text}, got {v}")
    return v


def choice(
    where: str, t: Mapping[str, Any], key: str, allowed: tuple[str, ...], default: str | None
) -> str:
    if key not in t:
        if default is None:
            raise ScenarioError(f"{where} {key}: required; one of {', '.join(allowed)}")
        return default
    v = t[key]
    if v not in allowed:
        raise ScenarioError(f"{where} {key}: must be one of {', '.join(allowed)}, got {v!r}")
    return str(v)


def xy(where: str, key: str, v: Any) -> tuple[float, float]:
    ok = (
        isinstance(v, list)
        and len(v) == 2
        and all(
            not isinstance(c, bool) and isinstance(c, int | float) and math.isfinite(c) for c in v
        )
    )
    if not ok:
        raise ScenarioError(f"{where} {key}: must be [x, y] with finite numbers, got {v!r}")
    return (float(v[0]), float(v[1]))
