from __future__ import annotations

import numpy as np
import pytest

from conga.metrics import align, rms, settle_time, tracking_errors

T = np.arange(0, 10, 0.01)


def test_settle_time_needs_the_hold() -> None:
    ok = T >= 3.0
    assert settle_time(T, ok, 2.0, hold_s=1.0) == pytest.approx(1.0)
    # A violation later restarts the clock.
    ok2 = ok & ~((T > 3.5) & (T < 3.6))
    assert settle_time(T, ok2, 2.0, hold_s=1.0) == pytest.approx(1.6, abs=0.011)
    assert settle_time(T, np.zeros_like(T, dtype=bool), 2.0) is None


def test_settle_cut_by_next_event_counts_but_not_by_end_of_data() -> None:
    ok = T >= 9.5
    assert settle_time(T, ok, 9.0, hold_s=1.0) is None
    ok = T >= 4.5
    assert settle_time(T, ok, 4.0, hold_s=1.0, t_next_event_s=5.0) == pytest.approx(0.5)


def test_tracking_errors_cross_track_sign() -> None:
    ref = np.array([[0.0, 0.0, np.pi / 2]])
    truth = np.array([[-0.1, 0.0, np.pi / 2 + 0.2]])  # left of a path heading north
    pos, head, cross = tracking_errors(truth, ref)
    assert pos[0] == pytest.approx(0.1) and head[0] == pytest.approx(0.2)
    assert cross[0] == pytest.approx(0.1)


def test_align_and_rms() -> None:
    ia, ib = align(np.array([1, 2, 3, 5]), np.array([2, 3, 4, 5]))
    assert ia.tolist() == [1, 2, 3] and ib.tolist() == [0, 1, 3]
    assert rms(np.array([3.0, -3.0])) == 3.0
