"""Run metrics from time series: errors, settle times, spacing. Shared by tests, sim and report."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def rms(x: FloatArray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


def settle_time(
    t_s: FloatArray,
    ok: BoolArray,
    t_event_s: float,
    *,
    hold_s: float = 1.0,
    t_next_event_s: float | None = None,
) -> float | None:
    """Seconds from ``t_event_s`` until ``ok`` holds and keeps holding for ``hold_s``.

    ``ok`` is one boolean per sample (every robot within tolerance). A run of ``ok`` cut short by the
    next event (``t_next_event_s``) also counts as settled; one cut short by the end of the data does
    not (we cannot know it would have held). ``None`` if it never settles.
    """
    end = np.inf if t_next_event_s is None else t_next_event_s
    sel = (t_s >= t_event_s) & (t_s < end)
    ts, oks = t_s[sel], ok[sel]
    run_start: float | None = None
    for t, good in zip(ts, oks, strict=True):
        if not good:
            run_start = None
            continue
        if run_start is None:
            run_start = float(t)
        if t - run_start >= hold_s - 1e-9:
            return run_start - t_event_s
    if run_start is not None and t_next_event_s is not None:
        return run_start - t_event_s
    return None
