"""services.common.yielding: work after a deadline runs at the lowest real-time priority, then goes
back."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable

import pytest

from services.common.yielding import Yielding


def _in_thread(fn: Callable[[], object]) -> object:
    """Run fn on a fresh thread (scheduling is per thread: the test's own is never changed)."""
    out: list[object] = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join(10.0)
    assert out, "the thread failed"
    return out[0]


def _fifo_permitted() -> bool:
    def probe() -> bool:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except PermissionError:
            return False
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True

    return bool(_in_thread(probe))


def test_an_ordinary_thread_runs_the_block_as_it_is() -> None:
    def body() -> tuple[int, int, int]:
        y = Yielding()
        with y:
            inside = os.sched_getscheduler(0)
        return inside, os.sched_getscheduler(0), y.yields

    assert _in_thread(body) == (os.SCHED_OTHER, os.SCHED_OTHER, 0)


@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO not permitted here (needs root)")
def test_a_fifo_thread_yields_in_the_block_and_goes_back_even_on_an_error() -> None:
    def body() -> list[tuple[int, int]]:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(7))
        y = Yielding()
        seen = []
        with y:
            seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        try:
            with y:
                raise RuntimeError("in the block")
        except RuntimeError:
            pass
        seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        seen.append((y.yields, int(y.enabled)))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return seen

    assert _in_thread(body) == [
        (os.SCHED_FIFO, 1),
        (os.SCHED_FIFO, 7),
        (os.SCHED_FIFO, 7),
        (2, 1),
    ]


def test_refused_to_go_back_it_stays_ordinary_says_so_and_stops_yielding(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    calls: list[int] = []

    def fake_set(pid: int, policy: int, param: os.sched_param) -> None:
        calls.append(param.sched_priority)
        if param.sched_priority > 1:
            raise PermissionError("not permitted")

    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_FIFO)
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(11))
    monkeypatch.setattr(os, "sched_setscheduler", fake_set)
    y = Yielding()
    with y:
        pass
    assert calls == [1, 11] and not y.enabled
    assert "could not return to SCHED_FIFO 11" in caplog.text
    with y:
        pass
    assert calls == [1, 11]  # no more yielding
