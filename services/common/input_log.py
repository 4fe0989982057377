"""The input log of a service: every call into its core, appended to ``RUN_DIR/inputs/<process>.msgpack``.

Records (:mod:`conga.input_record`) are kept as the objects already in hand (a struct built
around them: no encoding on the control path) and written in batches of ``batch`` records (64: ~0.1 ms of encoding for the coordinator's), and
on ``close()``; a process killed outright loses at most its last batch, and what was written
reads back (a torn last record is ignored). The file is bounded (``max_bytes``): past it,
logging stops with one warning (a replay then covers the run's first part).
"""

from __future__ import annotations

import logging
from pathlib import Path

from conga import input_record as ir

log = logging.getLogger(__name__)

DIR = "inputs"
SUFFIX = ".msgpack"
BATCH = 64
MAX_BYTES = 512 << 20


def path_for(run_dir: Path, process: str) -> Path:
    return run_dir / DIR / f"{process}{SUFFIX}"


class InputLog:
    """Append-only writer of one process's input log (one per process incarnation)."""

    def __init__(
        self, path: Path, header: ir.Header, *, batch: int = BATCH, max_bytes: int = MAX_BYTES
    ) -> None:
        if batch < 1 or max_bytes < 1:
            raise ValueError(f"batch ({batch}) and max_bytes ({max_bytes}) must be >= 1")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._file = path.open("wb")
        self._pending: list[ir.Record] = [header]
        self._batch = batch
        self._max_bytes = max_bytes
        self.written_bytes = 0
        self.records = 0
        self.full = False
        self.flush()  # the header at once: a log that exists names its writer

    def add(self, record: ir.Record) -> None:
        """Queue one record (written with the next batch)."""
        pending = self._pending
        pending.append(record)
        if len(pending) >= self._batch:
            self.flush()

    def flush(self) -> None:
        pending, self._pending = self._pending, []
        if self.full or not pending or self._file.closed:
            return
        data = ir.encode(pending)
        if self.written_bytes + len(data) > self._max_bytes:
            self.full = True
            log.warning("input log %s reached %d bytes: not logging more", self.path,
                        self.written_bytes)  # fmt: skip
            return
        self._file.write(data)
        self._file.flush()
        self.written_bytes += len(data)
        self.records += len(pending)

    def close(self) -> None:
        """Write what is queued and close; later calls are no-ops."""
        if self._file.closed:
            return
        try:
            self.flush()
        finally:
            self._file.close()


def read(path: Path) -> tuple[list[ir.Record], int]:
    """The records of the log at ``path`` and the bytes of its torn tail (0: it was closed)."""
    return ir.split(path.read_bytes())
