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


def align(
    t_a: NDArray[np.int64], t_b: NDArray[np.int64]
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Indices of the samples two series share (equal stamps), for comparing them row by row."""
    common, ia, ib = np.intersect1d(t_a, t_b, assume_unique=False, return_indices=True)
    del common
    return ia, ib


def tracking_errors(
    truth_xyt: FloatArray, ref_xyt: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Position error norm, absolute heading error and signed cross-track error (``(N, 3)`` rows).

    Cross-track is the error across the reference heading (left of the path positive).
    """
    dx = truth_xyt[:, 0] - ref_xyt[:, 0]
    dy = truth_xyt[:, 1] - ref_xyt[:, 1]
    pos: FloatArray = np.hypot(dx, dy)
    head: FloatArray = np.abs((truth_xyt[:, 2] - ref_xyt[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    th = ref_xyt[:, 2]
    cross: FloatArray = -np.sin(th) * dx + np.cos(th) * dy
    return pos, head, cross


def percentile(x: FloatArray, q: float) -> float | None:
    return float(np.percentile(x, q)) if len(x) else None
