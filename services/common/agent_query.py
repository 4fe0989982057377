"""Asking the agents for their state (a restarting coordinator): the querying side of the
contract in :mod:`conga.agent_state`.

A session that has just opened does not know the queryables yet (declarations travel after the
links come up): a query sent at once may find nobody. :func:`query_agents` therefore first waits for
the agents' liveliness tokens (declared after the queryable), or is told whom to expect, and asks
again until those answered or the timeout passed.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Collection

import zenoh

from conga import keys
from conga.agent_state import AgentSnapshot, collect

ASK_EVERY_S = 0.25
DISCOVER_S = 1.0
"""How long query_agents looks for a first agent token when not told whom to expect."""
SETTLE_S = 0.2
"""After the first token, how long more tokens may take to show up."""


def live_agents(session: zenoh.Session, fleet: str, timeout_s: float) -> set[str]:
    """The robots whose agents hold liveliness tokens, as far as ``session`` learns in time.

    Waits up to ``timeout_s`` for a first token, then ``SETTLE_S`` for the rest; none in time:
    an empty set (a fleet that is not running yet).
    """
    seen: set[str] = set()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with contextlib.suppress(ValueError):  # a token outside the agent keys
                seen.add(keys.robot_from_key(str(sample.key_expr)))

    sub = session.liveliness().declare_subscriber(keys.all_alive(fleet), on_token, history=True)
    try:
        deadline = time.monotonic() + timeout_s
        while not seen and time.monotonic() < deadline:
            time.sleep(0.01)
        if seen:
            time.sleep(min(SETTLE_S, max(0.0, deadline - time.monotonic())))
        return set(seen)
    finally:
        sub.undeclare()


def query_agents(
    session: zenoh.Session,
    fleet: str,
    timeout_s: float,
    *,
    robots: Collection[str] | None = None,
) -> dict[str, AgentSnapshot]:
    """Ask the agents of ``fleet`` for their state, within ``timeout_s`` of wall time.

    Expected: ``robots``, or (None) the agents whose liveliness tokens show up within
    ``DISCOVER_S`` (:func:`live_agents`; none: an empty answer). Asks every ``ASK_EVERY_S``
    until every expected robot answered (a dead one makes this take the whole timeout).
    """
    deadline = time.monotonic() + timeout_s
    expected = (
        live_agents(session, fleet, min(DISCOVER_S, timeout_s)) if robots is None else set(robots)
    )
    found: dict[str, AgentSnapshot] = {}
    while expected - set(found) and time.monotonic() < deadline:
        samples = []
        for reply in session.get(
            keys.all_agent_state(fleet),
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=max(0.01, min(ASK_EVERY_S, deadline - time.monotonic())),
        ):
            if reply.ok is not None:
                samples.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        found.update(collect(samples))
        if expected - set(found):
            time.sleep(max(0.0, min(ASK_EVERY_S, deadline - time.monotonic())))
    return found
