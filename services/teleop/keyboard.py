"""The keyboard operator: keys to TeleopCommands, and a terminal reader that always restores.

The terminal goes to cbreak mode (no echo, no line buffering, one key at a time) rather than full
raw mode: Ctrl-C still raises SIGINT, which the runner turns into a clean stop, and log lines on
stderr keep their carriage returns. :class:`KeyboardReader.close` puts the saved attributes back;
the runner calls it from a ``finally`` after SIGINT / SIGTERM too.
"""

from __future__ import annotations

import logging
import math
import os
import select
import termios
import time
import tty
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from conga.messages import TeleopKind
from services.teleop.script import Planned

_log = logging.getLogger(__name__)

HELP = """keyboard teleop:
  left / a      turn left  (by --turn-step-rad)
  right / d     turn right
  up / w        faster     (by --speed-step-mps)
  down / s      slower
  space         stop       r  resume
  e             EMERGENCY STOP (latched)     x  release the emergency stop
  q / Ctrl-C    quit (the fleet is told to stop)"""

_ARROWS = {"A": "up", "B": "down", "C": "right", "D": "left"}
QUIT_KEYS = frozenset({"q", "Q"})
_ESC = "\x1b"


class KeyboardError(RuntimeError):
    """Keyboard mode without a terminal, or a terminal that cannot be configured."""


def check_steps(turn_step_rad: float, speed_step_mps: float) -> None:
    """KeyboardError unless both steps are positive and a turn is less than half a circle."""
    for name, value in (("turn_step_rad", turn_step_rad), ("speed_step_mps", speed_step_mps)):
        if not (math.isfinite(value) and value > 0):
            raise KeyboardError(f"{name}: must be finite and > 0, got {value!r}")
    if not turn_step_rad < math.pi:  # a TeleopCommand's turn is within ±π
        raise KeyboardError(f"turn_step_rad: must be < pi, got {turn_step_rad!r}")


@dataclass(frozen=True, kw_only=True)
class KeyBindings:
    max_speed_mps: float
    """The fastest the keys may ask: the line's slowest kind's limit
    (:func:`conga.kinds.line_speed_limit_mps`); no default, so no fleet gets another's cap."""
    turn_step_rad: float = 0.2
    speed_step_mps: float = 0.02

    def __post_init__(self) -> None:
        check_steps(self.turn_step_rad, self.speed_step_mps)
        if not (math.isfinite(self.max_speed_mps) and self.max_speed_mps > 0):
            raise KeyboardError(
                f"max_speed_mps: must be finite and > 0, got {self.max_speed_mps!r}"
            )


@dataclass(frozen=True, kw_only=True)
class KeyAction:
    kind: TeleopKind
    value: float = 0.0


_FIXED = {
    " ": TeleopKind.STOP,
    "r": TeleopKind.RESUME,
    "e": TeleopKind.ESTOP,
    "x": TeleopKind.RELEASE,
}
_TURN = {"left": 1.0, "a": 1.0, "right": -1.0, "d": -1.0}
_SPEED = {"up": 1.0, "w": 1.0, "down": -1.0, "s": -1.0}


def key_to_action(key: str, speed_mps: float, bindings: KeyBindings) -> KeyAction | None:
    """The command for one key (None: not bound); ``speed_mps`` is the current commanded speed."""
    name = key.lower() if len(key) == 1 else key
    if name in _FIXED:
        return KeyAction(kind=_FIXED[name])
    if name in _TURN:
        return KeyAction(kind=TeleopKind.TURN, value=_TURN[name] * bindings.turn_step_rad)
    if name in _SPEED:
        target = speed_mps + _SPEED[name] * bindings.speed_step_mps
        clamped = min(max(target, 0.0), bindings.max_speed_mps)
        return KeyAction(kind=TeleopKind.SPEED, value=round(clamped, 9))
    return None


def split_keys(data: str) -> tuple[list[str], str]:
    """Key names in ``data`` (arrows as "up"/"down"/"left"/"right") and an unfinished tail.

    Escape sequences we do not bind (function keys, ``ESC [ 5 ~``...) are skipped whole.
    """
    keys: list[str] = []
    i = 0
    while i < len(data):
        if data[i] != _ESC:
            keys.append(data[i])
            i += 1
            continue
        if i + 1 == len(data):
            return keys, data[i:]  # the rest of the sequence is still on its way
        intro = data[i + 1]
        if intro not in "[O":
            i += 1  # a lone Escape
            continue
        end = i + 2
        while intro == "[" and end < len(data) and data[end] in "0123456789;":
            end += 1  # CSI parameters
        if end == len(data):
            return keys, data[i:]
        if end == i + 2 and data[end] in _ARROWS:
            keys.append(_ARROWS[data[end]])
        i = end + 1
    return keys, ""


class KeyboardReader:
    """Key presses from a terminal file descriptor in cbreak mode; restores it on close()."""

    def __init__(self, fd: int) -> None:
        if not os.isatty(fd):
            raise KeyboardError(f"--keyboard needs a terminal, but fd {fd} is not a tty")
        self._fd = fd
        self._saved: list[Any] | None = None
        self._tail = ""
        self._eof = False

    @property
    def is_open(self) -> bool:
        return self._saved is not None

    def open(self) -> None:
        if self._saved is not None:
            return
        try:
            saved = termios.tcgetattr(self._fd)
            tty.setcbreak(self._fd, termios.TCSANOW)
        except termios.error as exc:
            raise KeyboardError(f"cannot put fd {self._fd} in cbreak mode: {exc}") from exc
        self._saved = saved

    def read_keys(self, timeout_s: float) -> list[str]:
        """Keys pressed, waiting at most ``timeout_s`` for the first one."""
        if self._eof:
            time.sleep(timeout_s)  # nothing will come; do not spin on a readable EOF
            return []
        ready, _, _ = select.select([self._fd], [], [], timeout_s)
        if not ready:
            return []
        data = os.read(self._fd, 64)
        if not data:
            self._eof = True
            return []
        keys, self._tail = split_keys(self._tail + data.decode("utf-8", errors="replace"))
        return keys

    def close(self) -> None:
        """Put the terminal back as it was; safe to call twice."""
        saved, self._saved = self._saved, None
        if saved is not None:
            termios.tcsetattr(self._fd, termios.TCSADRAIN, saved)

    def __enter__(self) -> KeyboardReader:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class KeyboardSource:
    """Keys as a teleop source, stamped with the latest tick's time (they apply at once)."""

    name = "keyboard"
    waits_for_input = True  # poll() blocks on the terminal

    def __init__(self, reader: KeyboardReader, bindings: KeyBindings, speed_mps: float) -> None:
        self._reader = reader
        self.bindings = bindings
        self.speed_mps = speed_mps
        self.finished = False
        """Set by the quit key; the keys after it in the same read are ignored."""

    def start(self) -> None:
        self._reader.open()
        _log.info("%s", HELP)

    def poll(self, now_ns: int | None, timeout_s: float) -> list[Planned]:
        out: list[Planned] = []
        for key in self._reader.read_keys(timeout_s):
            if key in QUIT_KEYS:
                _log.info("quit key: stopping")
                self.finished = True
                break
            action = key_to_action(key, self.speed_mps, self.bindings)
            if action is None:
                continue
            if action.kind is TeleopKind.SPEED:
                self.speed_mps = action.value
            out.append(Planned(kind=action.kind, value=action.value, stamp_ns=now_ns or 0))
        return out

    def close(self) -> None:
        self._reader.close()
