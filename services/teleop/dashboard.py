"""The keyboard operator's screen: one status line redrawn in place on the terminal.

The line goes to the terminal itself (the tty behind stdin, opened for writing), not to stdout:
under ``conga launch --keyboard`` teleop's stdout and stderr go to ``teleop.log``. It is redrawn
at most ``period_s`` apart (``\\r``, the text, clear to the end of the line) and cut to the
terminal's width so it never wraps. Log lines written to the same terminal first clear it (their
formatter is wrapped while the screen is open); the next redraw puts it back under them.
What the line says is :func:`services.teleop.status.status_line`'s (pure); this module only writes.
"""

from __future__ import annotations

import logging
import os

from conga.messages import CoordinatorStatus, Roster, TeleopKind
from services.teleop.status import (
    BehindWatch,
    Change,
    Sent,
    StatusState,
    after,
    line_view,
    status_line,
)

log = logging.getLogger(__name__)

CLEAR_LINE = "\r\x1b[K"
"""Carriage return, then erase to the end of the line (ECMA-48 EL 0)."""


class _ClearFirst(logging.Formatter):
    """A formatter that clears the status line before the record (and keeps the original)."""

    def __init__(self, inner: logging.Formatter | None) -> None:
        super().__init__()
        self.inner = inner or logging.Formatter()

    def format(self, record: logging.LogRecord) -> str:
        return CLEAR_LINE + self.inner.format(record)


def _same_terminal(stream: object, fd: int) -> bool:
    try:
        other = stream.fileno()  # type: ignore[attr-defined]
        if not os.isatty(other):
            return False
        return os.fstat(other).st_rdev == os.fstat(fd).st_rdev
    except (AttributeError, OSError, ValueError):
        return False


class TerminalDisplay:
    """One line on the terminal of ``tty_fd`` (writes through a descriptor of its own)."""

    def __init__(self, tty_fd: int, *, period_s: float = 0.2) -> None:
        self._tty_fd = tty_fd
        self.period_s = period_s
        self._fd: int | None = None
        self._last_s: float | None = None
        self._wrapped: list[logging.Handler] = []
        self.drawn = 0

    def open(self) -> None:
        if self._fd is not None:
            return
        try:
            self._fd = os.open(os.ttyname(self._tty_fd), os.O_WRONLY | os.O_NOCTTY)
        except OSError as exc:
            log.warning("no status line: cannot open the terminal for writing: %s", exc)
            return
        for handler in logging.getLogger().handlers:
            stream = getattr(handler, "stream", None)
            if isinstance(handler, logging.StreamHandler) and _same_terminal(stream, self._fd):
                handler.setFormatter(_ClearFirst(handler.formatter))
                self._wrapped.append(handler)

    def _write(self, text: str) -> None:
        if self._fd is None:
            return
        data = text.encode("utf-8", errors="replace")
        try:
            while data:
                data = data[os.write(self._fd, data) :]
        except OSError as exc:  # the terminal went away: carry on without the line
            log.warning("status line off: %s", exc)
            self._release()

    def width(self) -> int:
        try:
            return os.get_terminal_size(self._tty_fd).columns or 80
        except OSError:
            return 80

    def print_text(self, text: str) -> None:
        """Lines above the status line (the key help)."""
        self._write(CLEAR_LINE + text.replace("\n", "\r\n") + "\r\n")

    def draw(self, text: str, now_s: float, *, force: bool = False) -> bool:
        """Redraw the line with ``text`` unless the last redraw is under ``period_s`` old."""
        if not force and self._last_s is not None and now_s - self._last_s < self.period_s:
            return False
        self._last_s = now_s
        self._write(CLEAR_LINE + text)
        self.drawn += 1
        return True

    def _release(self) -> None:
        for handler in self._wrapped:
            fmt = handler.formatter
            if isinstance(fmt, _ClearFirst):
                handler.setFormatter(fmt.inner)
        self._wrapped.clear()
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def close(self) -> None:
        """Leave the last line standing, move below it; safe twice."""
        self._write("\r\n")
        self._release()


class Dashboard:
    """What the operator has sent and what the fleet says, drawn as the status line."""

    def __init__(
        self,
        display: TerminalDisplay,
        *,
        sent: Sent,
        max_speed_mps: float,
        limited_by: str,
        watch: BehindWatch,
        help_text: str = "",
    ) -> None:
        self.display = display
        self.sent = sent
        self.max_speed_mps = max_speed_mps
        self.limited_by = limited_by
        self.watch = watch
        self._help = help_text
        self.state: StatusState | None = None

    def start(self) -> None:
        self.display.open()
        if self._help:
            self.display.print_text(self._help)

    def on_sent(self, kind: TeleopKind, value: float) -> None:
        self.sent = after(self.sent, kind, value)

    def on_status(self, status: CoordinatorStatus) -> Change | None:
        return self.watch.offer(status)

    def draw(
        self,
        *,
        fleet: CoordinatorStatus | None,
        roster: Roster | None,
        status_age_s: float | None,
        now_s: float,
        held: int = 0,
        force: bool = False,
    ) -> None:
        self.state = StatusState(
            sent=self.sent,
            max_speed_mps=self.max_speed_mps,
            limited_by=self.limited_by,
            fleet=fleet,
            line=None if roster is None else line_view(roster),
            status_age_s=status_age_s,
            behind=self.watch.reason,
            held=held,
        )
        self.display.draw(status_line(self.state, self.display.width()), now_s, force=force)

    def close(self) -> None:
        self.display.close()
