"""LoopGuard on a fake clock, without its thread: when it acts, how often, what it says."""

from __future__ import annotations

import logging

import pytest

from services.robot_agent.loop_guard import LoopGuard


class Clock:
    def __init__(self) -> None:
        self.now_s = 50.0

    def __call__(self) -> float:
        return self.now_s


def _guard(sent: bool = True) -> tuple[LoopGuard, Clock, list[float]]:
    clock, stops = Clock(), []

    def stop_base(stalled_s: float) -> bool:
        stops.append(stalled_s)
        return sent

    return LoopGuard(0.25, stop_base, name="tb7", clock=clock), clock, stops


def test_nothing_before_the_loop_first_came_round() -> None:
    guard, clock, stops = _guard()
    clock.now_s += 100.0
    assert not guard.check() and stops == []


def test_one_stop_per_stall_longer_than_the_limit(caplog: pytest.LogCaptureFixture) -> None:
    guard, clock, stops = _guard()
    guard.came_round()
    clock.now_s += 0.25
    assert not guard.check()  # at the limit: not yet
    clock.now_s += 0.01
    with caplog.at_level(logging.WARNING):
        assert guard.check()
        clock.now_s += 1.0
        assert not guard.check()  # the same stall: once
        guard.came_round()
    assert stops == [pytest.approx(0.26)] and guard.stops == 1
    assert "tb7: the loop has not come round for 260 ms: zero command sent" in caplog.text
    assert "tb7: the loop came round again after 1260 ms" in caplog.text
    clock.now_s += 0.3  # a second stall is a second stop
    assert guard.check() and guard.stops == 2


def test_a_stop_that_could_not_be_sent_says_so(caplog: pytest.LogCaptureFixture) -> None:
    guard, clock, _ = _guard(sent=False)
    guard.came_round()
    clock.now_s += 0.5
    with caplog.at_level(logging.ERROR):
        assert guard.check()
    assert "could not send a zero command (the loop holds the driver)" in caplog.text


def test_a_limit_must_be_positive() -> None:
    with pytest.raises(ValueError, match="positive"):
        LoopGuard(0.0, lambda s: True, name="x")


def test_a_base_already_at_zero_is_not_sent_another(caplog: pytest.LogCaptureFixture) -> None:
    clock = Clock()
    guard = LoopGuard(0.25, lambda s: None, name="tb7", clock=clock)
    guard.came_round()
    clock.now_s += 0.3
    with caplog.at_level(logging.INFO):
        assert guard.check() and guard.stops == 1
    assert (
        "tb7: the loop has not come round for 300 ms (its last command was a zero)" in caplog.text
    )
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
