"""Order and freshness of streams (conga.freshness), on a fake wall clock: replays and forgeries
dropped, never adopted while the real stream lives; restarted or jumped sources followed again."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conga.freshness import FRAMES, MESSAGES, OrderConfig, SourceOrders, StreamOrder, Verdict

ACCEPT, OLD, AHEAD, OTHER, START = (
    Verdict.ACCEPT,
    Verdict.OLD,
    Verdict.AHEAD,
    Verdict.OTHER_EPOCH,
    Verdict.START,
)
RATE_HZ = 120.0
PERIOD_S = 1.0 / RATE_HZ
PERIOD_NS = 8_333_333
SOURCE = ("mocap_sim", 7)  # a frame stream's epoch: (source, epoch), as the services key it
PROPERTY = settings(deadline=None, max_examples=60)
SLACK_S = 1e-9  # wall times are sums of floats


class Source:
    """A source publishing at 120 Hz: counter and stamp rise together, on a fake wall clock."""

    def __init__(self, epoch: object, *, first: int = 0, stamp0_ns: int = 10**12) -> None:
        self.epoch = epoch
        self.number = first
        self.stamp_ns = stamp0_ns

    def next(self) -> tuple[object, int, int]:
        msg = (self.epoch, self.number, self.stamp_ns)
        self.number += 1
        self.stamp_ns += PERIOD_NS
        return msg


def run(order: StreamOrder, source: Source, t0_s: float, n: int) -> tuple[list[Verdict], float]:
    """Offer ``n`` messages of ``source`` from wall time ``t0_s``; the verdicts and the end time."""
    verdicts = []
    t = t0_s
    for k in range(n):
        t = t0_s + k * PERIOD_S
        verdicts.append(order.offer(*source.next(), t))
    return verdicts, t


def test_in_order_messages_are_accepted() -> None:
    order = StreamOrder(FRAMES)
    verdicts, _ = run(order, Source(SOURCE, first=5_000_000), 0.0, 600)
    assert verdicts == [ACCEPT] * 600
    assert (order.epoch, order.number, order.adoptions) == (SOURCE, 5_000_599, 1)
    assert order.stamp_ns == 10**12 + 599 * PERIOD_NS
    # dropped frames (gaps in the counter) and a repeated stamp are still in order
    assert order.offer(SOURCE, 5_000_605, order.stamp_ns + 6 * PERIOD_NS, 5.0) is ACCEPT
    assert order.offer(SOURCE, 5_000_606, order.stamp_ns, 5.0) is ACCEPT


def test_replays_duplicates_and_backwards_stamps_are_old() -> None:
    order = StreamOrder(FRAMES)
    run(order, Source(SOURCE), 0.0, 11)
    last = (order.number, order.stamp_ns)
    assert last == (10, 10**12 + 10 * PERIOD_NS)
    assert order.offer(SOURCE, 10, last[1], 0.1) is OLD  # a duplicate
    assert order.offer(SOURCE, 3, 10**12 + 3 * PERIOD_NS, 0.1) is OLD  # a replay
    assert order.offer(SOURCE, 0, 10**12, 0.1) is OLD
    assert order.offer(SOURCE, 11, last[1] - 1, 0.1) is OLD  # a newer counter, an older stamp
    assert order.offer(SOURCE, 10, last[1] + PERIOD_NS, 0.1) is OLD  # a newer stamp, same counter
    assert (order.number, order.stamp_ns) == last  # nothing of it was taken
    assert order.offer(SOURCE, 11, last[1] + PERIOD_NS, 0.1) is ACCEPT


def test_a_counter_or_stamp_too_far_ahead_is_ahead_and_the_allowance_grows_with_time() -> None:
    def fresh() -> StreamOrder:
        order = StreamOrder(FRAMES)
        assert order.offer(SOURCE, 100, 10**12, 10.0) is ACCEPT
        return order

    cfg = FRAMES
    assert (cfg.max_ahead, cfg.max_ahead_ns, cfg.ahead_per_s, cfg.ahead_ns_per_s) == (
        1000,
        10**9,
        2000.0,
        2.0e9,
    )
    # at once: up to 1000 numbers and 1 s of stamp ahead
    assert fresh().offer(SOURCE, 100 + 1000, 10**12, 10.0) is ACCEPT
    assert fresh().offer(SOURCE, 100 + 1001, 10**12, 10.0) is AHEAD
    assert fresh().offer(SOURCE, 101, 10**12 + 10**9, 10.0) is ACCEPT
    assert fresh().offer(SOURCE, 101, 10**12 + 10**9 + 1, 10.0) is AHEAD
    # half a second later: 1000 + 2000 * 0.5 numbers, 1 s + 2 * 0.5 s of stamp
    assert fresh().offer(SOURCE, 100 + 2000, 10**12, 10.5) is ACCEPT
    assert fresh().offer(SOURCE, 100 + 2001, 10**12, 10.5) is AHEAD
    assert fresh().offer(SOURCE, 101, 10**12 + 2 * 10**9, 10.5) is ACCEPT
    assert fresh().offer(SOURCE, 101, 10**12 + 2 * 10**9 + 1, 10.5) is AHEAD
    # an implausible message is not taken: the stream's position stays
    order = fresh()
    assert order.offer(SOURCE, 10**7, 10**12, 10.0) is AHEAD
    assert (order.number, order.stamp_ns) == (100, 10**12)
    assert order.offer(SOURCE, 101, 10**12 + PERIOD_NS, 10.0) is ACCEPT


def test_the_allowance_counts_from_the_last_message_used_not_the_last_offered() -> None:
    order = StreamOrder(FRAMES)
    assert order.offer(SOURCE, 0, 0, 0.0) is ACCEPT
    for k in range(1, 100):  # rejected forgeries do not move the clock the allowance counts from
        assert order.offer(SOURCE, 10**9 + k, k, k * 0.001) is AHEAD
    assert order.offer(SOURCE, 1501, 1, 0.25) is AHEAD  # 0.25 s since frame 0: 1000 + 500
    assert order.offer(SOURCE, 1500, 1, 0.25) is ACCEPT


@pytest.mark.parametrize(
    ("number", "stamp_ns"),
    [
        (lambda n: 2**62, lambda ns: ns),  # the forged pose: counter 2^62
        (lambda n: n + 10**7, lambda ns: ns),  # the forged tick: 10^7 ahead
        (lambda n: 2**63 - 1, lambda ns: 2**63 - 1),
        (lambda n: n + 2, lambda ns: ns + 10**7 * 10**9),  # a plausible counter, stamp 10^7 s on
    ],
    ids=["2^62", "10^7_ahead", "max", "stamp_ahead"],
)
def test_a_forged_message_far_ahead_is_dropped_and_never_adopted(
    number: Callable[[int], int], stamp_ns: Callable[[int], int]
) -> None:
    order = StreamOrder(FRAMES)
    real = Source(SOURCE)
    verdicts, t = run(order, real, 0.0, 300)
    assert verdicts == [ACCEPT] * 300
    forged = (SOURCE, number(real.number), stamp_ns(real.stamp_ns))
    assert order.offer(*forged, t) is AHEAD
    # the forger keeps at it every frame, with a consistent run of its own
    later = []
    for k in range(1, 2531):
        t += PERIOD_S
        later.append(order.offer(*real.next(), t))
        n, ns = forged[1] + k, forged[2] + k * PERIOD_NS
        if n < 2**63 and ns < 2**63:
            assert order.offer(SOURCE, n, ns, t) is AHEAD
    assert later == [ACCEPT] * 2530  # every later real frame is used
    assert order.number == 2829 and order.adoptions == 1


def test_another_epoch_is_not_taken_while_the_stream_lives() -> None:
    order = StreamOrder(FRAMES)
    real, stranger = Source(SOURCE), Source(("mocap_sim", 8))
    run(order, real, 0.0, 10)
    t = 10 * PERIOD_S
    for _ in range(500):  # a consistent stream of another epoch, interleaved: never adopted
        assert order.offer(*stranger.next(), t) is OTHER
        assert order.offer(*real.next(), t) is ACCEPT
        t += PERIOD_S
    assert order.epoch == SOURCE and order.adoptions == 1
    assert order.offer(("optitrack", 7), 0, 0, t) is OTHER  # another source: another epoch too


def _restart(cfg: OrderConfig, first_new: int) -> tuple[float, list[Verdict], StreamOrder]:
    """5 s of epoch A, 50 ms of nothing, then epoch B: (seconds from A's last message until B is
    adopted, B's verdicts, the order)."""
    order = StreamOrder(cfg)
    old_verdicts, t_last_old = run(order, Source("A"), 0.0, 600)
    assert old_verdicts == [ACCEPT] * 600
    new = Source("B", first=first_new, stamp0_ns=0)  # a simulator's clock starts again too
    t0 = t_last_old + 0.05
    verdicts, _ = run(order, new, t0, 240)
    first = verdicts.index(ACCEPT)
    return t0 + first * PERIOD_S - t_last_old, verdicts, order


def test_a_restarted_frame_source_is_followed_again_within_a_second() -> None:
    delay_s, verdicts, order = _restart(FRAMES, 0)
    assert FRAMES.silence_s - SLACK_S <= delay_s <= FRAMES.silence_s + PERIOD_S + SLACK_S
    assert delay_s < 1.0  # the bar
    first = verdicts.index(ACCEPT)
    assert first >= FRAMES.resync - 1
    assert verdicts[:first] == [OTHER] * first
    assert verdicts[first:] == [ACCEPT] * (240 - first)  # then followed
    assert (order.epoch, order.adoptions) == ("B", 2)
    assert order.offer("A", 600, 10**12 + 600 * PERIOD_NS, 10.0) is OTHER  # the old run is over


def test_a_restarted_source_may_count_from_anywhere_and_own_streams_resync_by_two() -> None:
    delay_s, verdicts, _ = _restart(FRAMES, 7_000_000)  # a motion-capture counter
    assert FRAMES.silence_s - SLACK_S <= delay_s <= FRAMES.silence_s + PERIOD_S + SLACK_S
    delay_s, verdicts, _ = _restart(MESSAGES, 0)  # a restarted coordinator's references
    assert MESSAGES.resync == 2
    assert MESSAGES.silence_s - SLACK_S <= delay_s <= MESSAGES.silence_s + PERIOD_S + SLACK_S
    assert verdicts[verdicts.index(ACCEPT) :] == [ACCEPT] * (240 - verdicts.index(ACCEPT))


def test_a_restart_needs_resync_consistent_messages_after_the_silence() -> None:
    cfg = dataclasses.replace(FRAMES, resync=3)
    order = StreamOrder(cfg)
    assert order.offer("A", 0, 0, 0.0) is ACCEPT
    # long after the old stream fell silent: the new epoch's third consistent message is taken
    assert [order.offer("B", k, k, 10.0 + k * 0.01) for k in range(3)] == [OTHER, OTHER, ACCEPT]
    order = StreamOrder(cfg)
    assert order.offer("A", 0, 0, 0.0) is ACCEPT
    # a run broken by a message that does not continue it starts again
    got = [
        order.offer("B", 0, 0, 10.0),
        order.offer("B", 10**6, 1, 10.01),  # implausibly far from the run: a new run
        order.offer("B", 1, 2, 10.02),  # not above the new run's counter: another new run
        order.offer("B", 2, 3, 10.03),
        order.offer("B", 3, 4, 10.04),
    ]
    assert got == [OTHER, OTHER, OTHER, OTHER, ACCEPT]


def test_a_stream_that_jumped_far_ahead_after_an_outage_is_picked_up_again() -> None:
    order = StreamOrder(FRAMES)
    real = Source(SOURCE)
    run(order, real, 0.0, 120)
    t_last = 119 * PERIOD_S
    # After 2 s of outage the source is back 10^6 frames on (the allowance is 1000 + 2000 * 2)
    real.number += 10**6
    real.stamp_ns += 2 * 10**9
    verdicts, _ = run(order, real, t_last + 2.0, 60)
    assert verdicts[:2] == [AHEAD, AHEAD]
    assert verdicts[2:] == [ACCEPT] * 58
    assert order.number == 120 + 10**6 + 59 and order.adoptions == 2
    # a jump right after the last frame: taken once the stream has been silent silence_s
    order = StreamOrder(FRAMES)
    real = Source(SOURCE)
    run(order, real, 0.0, 120)
    real.number += 10**6
    verdicts, _ = run(order, real, t_last + PERIOD_S, 60)
    first = verdicts.index(ACCEPT)
    assert verdicts[:first] == [AHEAD] * first
    waited_s = (first + 1) * PERIOD_S  # since the last frame before the jump
    assert FRAMES.silence_s - SLACK_S <= waited_s <= FRAMES.silence_s + PERIOD_S + SLACK_S
    assert verdicts[first:] == [ACCEPT] * (60 - first)


def test_silent() -> None:
    order = StreamOrder(FRAMES)
    assert order.silent(0.0)  # nothing followed yet
    assert order.offer(SOURCE, 0, 0, 1.0) is ACCEPT
    assert not order.silent(1.0) and not order.silent(1.29)
    assert order.silent(1.3)


def test_start_max_bounds_the_first_counter_of_the_first_stream() -> None:
    assert MESSAGES.start_max == 1000 and FRAMES.start_max is None
    order = StreamOrder(MESSAGES)
    assert order.offer(1, 1000, 0, 0.0) is START
    assert order.offer(1, 2**62, 0, 0.0) is START
    assert order.epoch is None and order.adoptions == 0
    assert order.offer(1, 999, 0, 0.0) is ACCEPT
    assert (order.epoch, order.number, order.adoptions) == (1, 999, 1)
    # a motion-capture counter may start anywhere
    frames = StreamOrder(FRAMES)
    assert frames.offer(SOURCE, 123_456_789, 0, 0.0) is ACCEPT


def test_a_receiver_joining_a_stream_already_past_start_max_follows_it() -> None:
    order = StreamOrder(MESSAGES)
    verdicts, _ = run(order, Source(42, first=1500), 0.0, 120)  # a running coordinator
    assert verdicts[0] is START  # one message alone is not believed
    assert ACCEPT in verdicts[: MESSAGES.resync]
    assert verdicts[MESSAGES.resync :] == [ACCEPT] * (120 - MESSAGES.resync)


@pytest.mark.xfail(
    reason="known limitation: a forgery in the real source's name that arrives before its very "
    "first message is followed, and replays never displace a followed stream; only "
    "authentication (the router's access control, issue [4/4]) stops it",
    strict=True,
)
def test_a_forged_first_message_is_not_followed_for_good() -> None:
    order = StreamOrder(FRAMES)
    order.offer(SOURCE, 2**62, 2**62, 0.0)  # today taken: there is nothing to compare it with
    verdicts, _ = run(order, Source(SOURCE), 0.01, 120)  # then the real source, for 1 s
    assert verdicts[-60:] == [ACCEPT] * 60
    assert order.number == 119


def test_bad_configs_are_rejected() -> None:
    for change, name in [
        ({"max_ahead": 0}, "max_ahead"),
        ({"max_ahead_ns": -1}, "max_ahead_ns"),
        ({"ahead_per_s": -1.0}, "ahead_per_s"),
        ({"ahead_ns_per_s": float("nan")}, "ahead_ns_per_s"),
        ({"silence_s": -0.1}, "silence_s"),
        ({"silence_s": float("nan")}, "silence_s"),
        ({"resync": 0}, "resync"),
        ({"start_max": 0}, "start_max"),
    ]:
        with pytest.raises(ValueError, match=name):
            dataclasses.replace(FRAMES, **change)
    with pytest.raises(ValueError, match="max_sources"):
        SourceOrders(MESSAGES, max_sources=0)


# --- one order per source ------------------------------------------------------------------------


def test_source_orders_keep_one_order_per_source() -> None:
    orders = SourceOrders(MESSAGES)
    assert orders.offer("keyboard-a", 0, 0, 0.0) is ACCEPT
    assert orders.offer("script-b", 0, 0, 0.0) is ACCEPT  # its own counter
    assert orders.offer("keyboard-a", 1, 0, 0.1) is ACCEPT
    assert orders.offer("script-b", 0, 0, 0.1) is OLD
    assert orders.offer("keyboard-a", 1, 0, 0.1) is OLD
    assert orders.offer("script-b", 5000, 0, 0.1) is AHEAD
    assert orders.offer("script-b", 1, 0, 0.1) is ACCEPT
    assert orders.offer("new-c", 1000, 0, 0.1) is START  # a new source counts from below 1000


def test_source_orders_forget_the_least_recently_used_beyond_max_sources() -> None:
    orders = SourceOrders(MESSAGES, max_sources=3)
    for source in ("a", "b", "c"):
        assert orders.offer(source, 5, 0, 0.0) is ACCEPT
    assert orders.offer("a", 5, 0, 0.0) is OLD  # a is used: b is now the least recent
    assert orders.offer("d", 5, 0, 0.0) is ACCEPT  # the fourth source: b is forgotten
    assert orders.offer("a", 5, 0, 0.0) is OLD
    assert orders.offer("c", 5, 0, 0.0) is OLD
    assert orders.offer("d", 5, 0, 0.0) is OLD
    assert orders.offer("b", 5, 0, 0.0) is ACCEPT  # a new stream again (and a is forgotten now)
    assert orders.offer("c", 5, 0, 0.0) is OLD
    assert orders.offer("a", 5, 0, 0.0) is ACCEPT


def test_a_flood_of_invented_sources_keeps_at_most_max_sources() -> None:
    orders = SourceOrders(MESSAGES)  # 64 by default
    assert orders.offer("operator", 7, 0, 0.0) is ACCEPT
    for k in range(63):
        assert orders.offer(f"forged-{k}", 0, 0, 0.0) is ACCEPT
    assert orders.offer("operator", 7, 0, 0.0) is OLD  # still remembered among 64
    for k in range(63, 63 + 64):
        orders.offer(f"forged-{k}", 0, 0, 0.0)
    assert orders.offer("operator", 7, 0, 0.0) is ACCEPT  # forgotten: only 64 are kept


# --- properties ----------------------------------------------------------------------------------


@st.composite
def forgery(draw: st.DrawFn, number: int, stamp_ns: int) -> tuple[object, int, int]:
    """A message the followed stream (at ``number``, ``stamp_ns``) must not take while it lives."""
    big = st.integers(0, 2**63 - 1)
    kind = draw(st.sampled_from(["epoch", "replay", "backwards", "ahead", "stamp_ahead"]))
    if kind == "epoch":
        epoch = draw(st.sampled_from([("mocap_sim", 8), ("optitrack", 7), "x", 0]))
        return epoch, draw(big), draw(big)
    if kind == "replay":
        return SOURCE, draw(st.integers(0, number)), draw(big)
    if kind == "backwards":
        return SOURCE, draw(st.integers(number + 1, 2**63 - 1)), draw(st.integers(0, stamp_ns - 1))
    if kind == "ahead":
        return SOURCE, draw(st.integers(number + 1100, 2**63 - 1)), draw(big)
    return (
        SOURCE,
        draw(st.integers(number + 1, 2**63 - 1)),
        draw(st.integers(stamp_ns + 2 * 10**9, 2**63 - 1)),
    )


@PROPERTY
@given(data=st.data(), counts=st.lists(st.integers(0, 4), min_size=1, max_size=150))
def test_forgeries_interleaved_with_a_live_stream_never_displace_it(
    data: st.DataObject, counts: list[int]
) -> None:
    order = StreamOrder(FRAMES)
    real = Source(SOURCE)
    t = 0.0
    assert order.offer(*real.next(), t) is ACCEPT
    for n_forged in counts:
        for _ in range(n_forged):
            assert order.number is not None and order.stamp_ns is not None
            forged = data.draw(forgery(order.number, order.stamp_ns))
            assert order.offer(*forged, t) is not ACCEPT
        t += PERIOD_S
        assert order.offer(*real.next(), t) is ACCEPT  # every real message after the first
    assert order.epoch == SOURCE and order.adoptions == 1


@PROPERTY
@given(data=st.data(), replays=st.lists(st.integers(0, 3), min_size=60, max_size=60))
def test_a_replayed_old_frame_does_not_delay_a_restart(
    data: st.DataObject, replays: list[int]
) -> None:
    order = StreamOrder(FRAMES)
    _, t_last = run(order, Source("A"), 0.0, 300)
    captured = data.draw(st.integers(0, 299))  # one frame of the old run, sent again and again
    new = Source("B", stamp0_ns=0)
    adopted_at = None
    for k, n in enumerate(replays):
        t = t_last + 0.05 + k * PERIOD_S
        for _ in range(n):
            verdict = order.offer("A", captured, 10**12 + captured * PERIOD_NS, t)
            assert verdict is (OLD if adopted_at is None else OTHER)
        if order.offer(*new.next(), t) is ACCEPT and adopted_at is None:
            adopted_at = t
    assert adopted_at is not None
    assert adopted_at - t_last <= FRAMES.silence_s + PERIOD_S + SLACK_S


@PROPERTY
@given(
    offers=st.lists(
        st.tuples(
            st.sampled_from(["A", "B", "C"]),
            st.integers(0, 3000) | st.integers(0, 2**63 - 1),
            st.integers(0, 5 * 10**9) | st.integers(0, 2**63 - 1),
            st.floats(0.0, 0.5),
        ),
        max_size=80,
    ),
    cfg=st.sampled_from([FRAMES, MESSAGES]),
)
def test_what_is_taken_rises_within_a_stream_and_a_drop_changes_nothing(
    offers: list[tuple[str, int, int, float]], cfg: OrderConfig
) -> None:
    order = StreamOrder(cfg)
    t = 0.0
    last: tuple[str, int, int, float] | None = None
    prev: tuple[str, int, int] | None = None  # the offer before, whatever its verdict
    for epoch, number, stamp, dt in offers:
        t += dt
        before = (order.epoch, order.number, order.stamp_ns, order.adoptions)
        verdict = order.offer(epoch, number, stamp, t)
        came_after, prev = prev, (epoch, number, stamp)
        if verdict is not ACCEPT:
            assert (order.epoch, order.number, order.stamp_ns, order.adoptions) == before
            continue
        assert (order.epoch, order.number, order.stamp_ns) == (epoch, number, stamp)
        if order.adoptions == 1 and before[3] == 0 and cfg.start_max is not None:
            # the first stream: at once from below start_max, or (a receiver started late)
            # after a run of at least two rising messages of its epoch
            run = came_after is not None and came_after[0] == epoch and came_after[1] < number
            assert number < cfg.start_max or run, (number, came_after)
        if order.adoptions == before[3]:  # the followed stream went on: in order, plausibly
            assert last is not None and last[0] == epoch
            assert number > last[1] and stamp >= last[2]
            elapsed = t - last[3]
            assert number - last[1] <= cfg.max_ahead + cfg.ahead_per_s * elapsed
            assert stamp - last[2] <= cfg.max_ahead_ns + cfg.ahead_ns_per_s * elapsed
        else:  # adopted: the first stream, or after the followed one fell silent
            assert last is None or t - last[3] >= cfg.silence_s
        last = (epoch, number, stamp, t)
