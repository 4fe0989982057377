"""What an agent remembers for a restarted coordinator: the state-query contract (pure part).

The contract (agent side: ``services/robot_agent``; the querying side:
``services/common/agent_query.py``):

* Every agent declares a Zenoh queryable on ``keys.agent_state(fleet, robot)`` before its
  liveliness token, so an agent whose token is seen already answers.
* It answers any query (parameters and payload are ignored) from its loop thread with up to four
  replies, all on its own ``agent_state`` key, each the ``encode()`` of one :mod:`conga.messages`
  message, in this order: its ``AgentStatus`` now (always), the last ``References`` it used, the
  last ``PathMessage`` and the last ``Roster`` it accepted (each only if it has one). It keeps only
  the path and roster of the coordinator whose references it follows (same epoch), so a stranger's
  well-formed roster is not stored.
* The replies share one key, so a querier must ask with ``consolidation=ConsolidationMode.NONE``.

:func:`replies` builds an agent's answer; :func:`collect` groups the replies a querier got into one
:class:`AgentSnapshot` per robot, skipping garbage and strays.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

from conga import keys
from conga.messages import (
    AgentStatus,
    DecodeError,
    Message,
    PathMessage,
    References,
    Roster,
    decode_any,
)

log = logging.getLogger(__name__)

MAX_REPLY_BYTES = 1 << 20


@dataclass(frozen=True, kw_only=True)
class AgentSnapshot:
    """One agent's answer: its status and the last references, path and roster it held."""

    robot_id: str
    status: AgentStatus
    references: References | None = None
    path: PathMessage | None = None
    roster: Roster | None = None


def replies(
    status: AgentStatus,
    references: References | None,
    path: PathMessage | None,
    roster: Roster | None,
) -> list[bytes]:
    """The payloads an agent answers a state query with, in contract order."""
    held: list[Message] = [status, *(m for m in (references, path, roster) if m is not None)]
    return [m.encode() for m in held]


def collect(samples: Iterable[tuple[str, bytes]]) -> dict[str, AgentSnapshot]:
    """Group (key, payload) replies into one snapshot per robot; garbage and strays are skipped.

    A reply counts only on a concrete ``agent_state`` key; a status only if it is that key's
    robot's, references only if they hold a reference for that robot (the path and roster are
    fleet-wide). An agent without a status reply is left out: it did not answer by the contract.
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
        if isinstance(msg, AgentStatus) and msg.robot_id != robot:
            continue
        if isinstance(msg, References) and msg.of(robot) is None:
            continue
        if isinstance(msg, AgentStatus | References | PathMessage | Roster):
            parts.setdefault(robot, {})[type(msg).__name__] = msg
    out = {}
    for robot, got in parts.items():
        status = got.get("AgentStatus")
        if not isinstance(status, AgentStatus):
            continue
        refs, path, roster = got.get("References"), got.get("PathMessage"), got.get("Roster")
        out[robot] = AgentSnapshot(
            robot_id=robot,
            status=status,
            references=refs if isinstance(refs, References) else None,
            path=path if isinstance(path, PathMessage) else None,
            roster=roster if isinstance(roster, Roster) else None,
        )
    return out
