"""The coordinator's liveliness gate: an agent's token going is news at the next frame, unless
it went with the router (then only if it does not come back once the router is)."""

from __future__ import annotations

from conga.liveliness_gate import LivelinessGate


def test_a_dead_agent_is_told_at_the_next_frame() -> None:
    g = LivelinessGate()
    g.router("r1", True, 0.0)
    assert g.token("tb1", True, 1.0) is True  # a token that comes is told at once
    assert g.token("tb1", False, 5.0) is False
    assert g.due(5.01, at_frame=True) == ["tb1"]
    assert g.due(5.02, at_frame=True) == []


def test_between_frames_a_delete_waits_a_moment_for_the_router_s_own_news() -> None:
    g = LivelinessGate(settle_s=0.05)
    g.router("r1", True, 0.0)
    g.token("tb1", False, 5.0)
    assert g.due(5.01, at_frame=False) == []
    assert g.due(5.06, at_frame=False) == ["tb1"]


def test_without_a_router_every_delete_goes_through() -> None:
    g = LivelinessGate()  # peers on one machine: no router transport ever
    g.token("tb1", False, 1.0)
    assert g.due(1.01, at_frame=True) == ["tb1"]


def test_tokens_that_went_with_the_router_and_came_back_are_forgotten() -> None:
    g = LivelinessGate(grace_s=1.0)
    g.router("r1", True, 0.0)
    for rid in ("tb1", "tb2", "tb3"):
        g.token(rid, False, 10.000)  # Zenoh drops them just before the transport's own event
    g.router("r1", False, 10.002)
    assert g.cut_off
    assert g.due(10.5, at_frame=False) == []  # no frames come while cut off, and none would be told
    g.router("r2", True, 11.0)  # the router restarted (a new zid)
    assert not g.cut_off
    assert g.token("tb3", True, 11.01) is True
    assert g.due(11.02, at_frame=True) == []  # tb1 and tb2 may still be on their way back
    g.token("tb1", True, 11.05)
    assert g.due(12.1, at_frame=True) == [
        "tb2"
    ]  # tb2 did not come back within the grace: it is gone


def test_a_delete_far_from_the_router_loss_is_not_excused() -> None:
    g = LivelinessGate(window_s=0.5)
    g.router("r1", True, 0.0)
    g.router("r1", False, 10.0)
    g.router("r1", True, 11.0)
    g.token("tb1", False, 20.0)  # a real loss, long after the router came back
    assert g.due(20.01, at_frame=True) == ["tb1"]
