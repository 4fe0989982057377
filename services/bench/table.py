"""What a benchmark returns: a titled table of rows (plain JSON values), plus how to print it."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Row = dict[str, Any]


class BenchError(RuntimeError):
    """A benchmark that could not measure what it is for (a run failed, data is missing)."""


@dataclass(frozen=True, kw_only=True)
class Table:
    """One benchmark's result: ``columns`` name the keys of each row, in print order."""

    name: str
    title: str
    columns: tuple[str, ...]
    rows: list[Row]
    notes: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "title": self.title,
            "columns": list(self.columns),
            "rows": [{k: _json_value(v) for k, v in r.items()} for r in self.rows],
            "notes": list(self.notes),
            "wall_s": round(self.wall_s, 1),
        }


def _json_value(v: Any) -> Any:
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float | np.floating):
        if not math.isfinite(v):
            return "-"
        a = abs(v)
        if a >= 100:
            return f"{v:.0f}"
        if a >= 10:
            return f"{v:.1f}"
        if a >= 0.1 or a == 0:
            return f"{v:.2f}"
        return f"{v:.3f}"
    return str(v)


def format_table(table: Table) -> str:
    """A Markdown table (prints readably in a terminal and pastes into the README as is)."""
    head = [f"### {table.title}", ""]
    cols = table.columns
    cells = [[cell(r.get(c)).replace("|", "/") for c in cols] for r in table.rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    # Text columns read left-aligned, numbers right-aligned (as a terminal table should).
    text = [
        any(isinstance(r.get(c), str) and cell(r.get(c)) != "-" for r in table.rows) for c in cols
    ]
    lines = [
        "| " + " | ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)) + " |",
        "|"
        + "|".join(("-" * (w + 1) + ("-" if t else ":")) for w, t in zip(widths, text, strict=True))
        + "|",
    ]
    for row in cells:
        padded = (
            v.ljust(w) if t else v.rjust(w) for v, w, t in zip(row, widths, text, strict=True)
        )
        lines.append("| " + " | ".join(padded) + " |")
    notes = [""] + [f"- {n}" for n in table.notes] if table.notes else []
    return "\n".join(head + lines + notes)


def percentiles(samples: Sequence[float] | np.ndarray, qs: Sequence[float]) -> list[float]:
    x = np.asarray(samples, dtype=float)
    if not len(x):
        return [math.nan for _ in qs]
    return [float(v) for v in np.percentile(x, qs)]


def load_text() -> str:
    """The machine's load right now, as ``uptime`` prints it (1, 5, 15 min)."""
    one, five, fifteen = os.getloadavg()
    return f"load {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"
