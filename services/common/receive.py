"""Zenoh callbacks that decode and hand over: garbage is counted and dropped, never raised."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import zenoh

from conga import keys
from conga.messages import DecodeError, Message
from services.common.mailbox import RateLimitedLog

SMALL_MESSAGE_BYTES = 16384
"""Largest payload decoded of the per-frame kinds (frame, references, command, odometry, teleop,
fault event; a frame of 256 robots is ~8 kB); anything bigger on those keys is dropped."""

M = TypeVar("M", bound=Message)


def decoding_callback(
    msg_cls: type[M],
    deliver: Callable[[M], None],
    problems: RateLimitedLog,
    *,
    max_bytes: int | None = None,
    robot_key: bool = False,
) -> Callable[[zenoh.Sample], None]:
    """A zenoh callback that decodes ``msg_cls`` and hands it on; garbage is counted and dropped.

    ``robot_key``: the message's ``robot_id`` must be the robot of the per-robot key it came on
    (a pose for tb1 published on tb2's key is dropped and counted as ``key_mismatch``).
    """
    limit = {} if max_bytes is None else {"max_bytes": max_bytes}

    def callback(sample: zenoh.Sample) -> None:
        try:
            msg = msg_cls.decode(sample.payload.to_bytes(), **limit)
        except DecodeError as exc:
            problems.warning("decode", "dropped a bad message on %s: %s", sample.key_expr, exc)
            return
        if robot_key:
            key = str(sample.key_expr)
            try:
                robot = keys.robot_from_key(key)
            except ValueError:
                robot = None
            if robot is None or robot != getattr(msg, "robot_id", None):
                problems.warning(
                    "key_mismatch",
                    "dropped a message for robot %r on %s",
                    getattr(msg, "robot_id", None),
                    key,
                )
                return
        deliver(msg)

    return callback


def in_link_order(
    callback: Callable[[zenoh.Sample], None],
) -> zenoh.handlers.Callback[zenoh.Sample]:
    """A handler that runs ``callback`` on zenoh's receiving thread, in the order the link delivered.

    zenoh-python's default for a plain function is one Python thread per subscriber, so samples
    of *different* subscribers (a tick's poses on one, its ``Tick`` on another) reach the callbacks
    in any order. Declare every subscriber whose relative order matters with this handler; the
    callback must only decode and hand over (it runs on the network thread).
    """
    return zenoh.handlers.Callback(callback, indirect=False)
