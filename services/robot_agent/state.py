"""What an agent remembers for a restarted coordinator, and how a coordinator asks for it.

The contract (agent side in :class:`~services.robot_agent.agent.AgentService`):

* Every agent declares a Zenoh queryable on ``keys.agent_state(fleet, robot)`` before its
  liveliness token, so an agent whose token is seen already answers.
* It answers any query (parameters and payload are ignored) from its loop thread, within one loop
  step (~50 ms of wall time), with up to four replies, all on its own ``agent_state`` key, each the
  ``encode()`` of one :mod:`conga.messages` message, in this order: its ``AgentStatus`` now
  (always; ``last_s_m`` is its last reference's s), the last ``Reference`` it accepted, the last
  ``PathMessage`` and the last ``Roster`` it accepted (each only if it has one). The agent keeps
  the path and roster the coordinator republishes every second (replays of older ones are
  dropped, see :mod:`.inputs`).
* The replies share one key, so a querier must ask with ``consolidation=ConsolidationMode.NONE``
  (the default keeps one reply per key). :func:`query_agents` does that and groups the replies.
* A session that has just opened does not know the queryables yet (declarations travel after the
  links come up): a query sent at once may find nobody. :func:`query_agents` therefore first
  waits for the agents' liveliness tokens (declared after the queryable), or is told whom to
  expect, and asks again until those answered or the timeout passed.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Collection, Iterable
from dataclasses import dataclass

import zenoh

from conga import keys
from conga.messages import (
    AgentStatus,
    DecodeError,
    Message,
    PathMessage,
    Reference,
    Roster,
    decode_any,
)

log = logging.getLogger(__name__)

MAX_REPLY_BYTES = 1 << 20
ASK_EVERY_S = 0.25
DISCOVER_S = 1.0
"""How long query_agents looks for a first agent token when not told whom to expect."""
SETTLE_S = 0.2
"""After the first token, how long more tokens may take to show up."""


@dataclass(frozen=True, kw_only=True)
class AgentSnapshot:
    """One agent's answer: its status and the last reference, path and roster it held."""

    robot_id: str
    status: AgentStatus
    reference: Reference | None = None
    path: PathMessage | None = None
    roster: Roster | None = None


def replies(
    status: AgentStatus,
    reference: Reference | None,
    path: PathMessage | None,
    roster: Roster | None,
) -> list[bytes]:
    """The payloads an agent answers a state query with, in contract order."""
    held: list[Message] = [status, *(m for m in (reference, path, roster) if m is not None)]
    return [m.encode() for m in held]


def collect(samples: Iterable[tuple[str, bytes]]) -> dict[str, AgentSnapshot]:
    """Group (key, payload) replies into one snapshot per robot; garbage and strays are skipped.

    A reply counts only on a concrete ``agent_state`` key, and each message only if it is about
    that key's robot (the path and roster are fleet-wide). An agent without a status reply is left
    out: it did not answer by the contract.
    """
    parts: dict[str, dict[str, Message]] = {}
    for key, payload in samples:
        try:
            robot = keys.robot_from_key(key)
            msg = decode_any(payload, max_bytes=MAX_REPLY_BYTES)
        except (ValueError, DecodeError) as exc:  # DecodeError is a ValueError: listed to say so
            log.warning("skipped a bad agent state reply on %s: %s", key, exc)
            continue
        if key != keys.agent_state(key.split("/")[1], robot):
            continue  # another per-robot key (robot_from_key checked the fleet chunk)
        mine = getattr(msg, "robot_id", robot) == robot
        if isinstance(msg, AgentStatus | Reference | PathMessage | Roster) and mine:
            parts.setdefault(robot, {})[type(msg).__name__] = msg
    out = {}
    for robot, got in parts.items():
        status = got.get("AgentStatus")
        if not isinstance(status, AgentStatus):
            continue
        ref, path, roster = got.get("Reference"), got.get("PathMessage"), got.get("Roster")
        out[robot] = AgentSnapshot(
            robot_id=robot,
            status=status,
            reference=ref if isinstance(ref, Reference) else None,
            path=path if isinstance(path, PathMessage) else None,
            roster=roster if isinstance(roster, Roster) else None,
        )
    return out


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
