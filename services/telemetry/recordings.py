"""Reading a run's `.rrd` back into numbers (the report and the tests)."""

from __future__ import annotations

import pathlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from rerun.chunk import RrdReader

from conga.entities import PROCESS_PREFIX
from services.telemetry.errors import TelemetryError

SIM_TIMELINE: Final = "sim_time"
UNTIMED_NS: Final = int(np.iinfo(np.int64).min)
"""Time reported for text events logged before the first `set_time` (it is NaT as int64)."""
_SCALARS_COL: Final = "Scalars:scalars"
_NAMES_COL: Final = "SeriesLines:names"
_TEXT_COL: Final = "TextLog:text"


Series = tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]


@dataclass(frozen=True, kw_only=True)
class RecordingData:
    """What a `.rrd` holds, as numbers: scalar series on sim_time, text events, entities.

    An entity holding several scalars per row (a group of series sharing stamps, named by its
    static ``SeriesLines``) reads as one series per name: ``robots/tb1/truth`` holding x, y,
    theta gives ``robots/tb1/truth/x`` ... (the paths of :func:`conga.entities.robot_series`)."""

    path: pathlib.Path
    application_id: str
    recording_id: str
    has_blueprint: bool
    entities: frozenset[str]
    series_by_entity: Mapping[str, Series]
    events: tuple[tuple[int, str, str], ...]

    def entity_paths(self) -> list[str]:
        return sorted(self.entities)

    def series_entities(self) -> list[str]:
        return sorted(self.series_by_entity)

    def series(self, entity: str) -> Series:
        """(t_ns int64, values float64) sorted by time; rows without sim_time are left out."""
        found = self.series_by_entity.get(entity)
        if found is None:
            known = ", ".join(self.series_entities()[:20])
            raise TelemetryError(f"no scalar series {entity!r} in {self.path}; known: {known}")
        return found[0].copy(), found[1].copy()

    def text_events(self) -> list[tuple[int, str, str]]:
        """(t_ns, entity, text) sorted by time; untimed events come first with UNTIMED_NS."""
        return list(self.events)

    def processes(self) -> list[str]:
        prefix = PROCESS_PREFIX
        return sorted(e[len(prefix) :] for e in self.entities if e.startswith(prefix))


def _times(batch: Any, num_rows: int) -> npt.NDArray[np.int64]:
    if SIM_TIMELINE not in batch.schema.names:
        return np.full(num_rows, UNTIMED_NS, dtype=np.int64)
    column = batch.column(SIM_TIMELINE).to_numpy(zero_copy_only=False)
    return np.asarray(column, dtype="timedelta64[ns]").astype(np.int64)


def _scalars(
    entity: str, batch: Any, t_ns: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """(t, values (rows, k)): the rows of one chunk holding k scalars each (k the widest row;
    rows with none are left out, rows of another width are an error)."""
    column = batch.column(_SCALARS_COL)
    lengths = np.asarray(column.value_lengths().fill_null(0).to_numpy(), dtype=np.int64)
    flat = np.asarray(column.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
    width = int(lengths.max()) if len(lengths) else 1
    keep = lengths > 0
    if np.any(lengths[keep] != width):
        raise TelemetryError(f"{entity}: rows with different numbers of scalars")
    t_kept = t_ns[keep]
    values = flat.reshape(-1, max(1, width))
    timed = t_kept != UNTIMED_NS
    return t_kept[timed], values[timed]


def _split(
    entity: str,
    pieces: list[tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]],
    names: tuple[str, ...] | None,
) -> dict[str, Series]:
    """One entity's chunks as series: itself if it holds one scalar per row, else one series
    ``entity/<name>`` per scalar (names from its SeriesLines, else the scalar's index)."""
    widths = {p[1].shape[1] for p in pieces}
    if len(widths) != 1:
        raise TelemetryError(f"{entity}: chunks with different numbers of scalars per row")
    (width,) = widths
    t_all = np.concatenate([p[0] for p in pieces])
    v_all = np.concatenate([p[1] for p in pieces])
    order = np.argsort(t_all, kind="stable")
    t_sorted, v_sorted = t_all[order], v_all[order]
    if width == 1:
        return {entity: (t_sorted, v_sorted[:, 0].copy())}
    labels = names if names is not None and len(names) == width else tuple(map(str, range(width)))
    return {
        f"{entity}/{label}": (t_sorted, v_sorted[:, i].copy()) for i, label in enumerate(labels)
    }


def read_recording(path: pathlib.Path) -> RecordingData:
    """Load one `.rrd` (one recording id) into numbers; raise TelemetryError when unreadable."""
    if not path.is_file():
        raise TelemetryError(f"recording {path} does not exist")
    try:
        reader = RrdReader(path)
        stores = reader.recordings()
        has_blueprint = bool(reader.blueprints())
    except (OSError, ValueError, RuntimeError) as err:
        raise TelemetryError(f"cannot read {path}: {err}") from err
    ids = sorted({s.recording_id for s in stores})
    if len(ids) != 1:
        raise TelemetryError(f"{path} must hold exactly one recording id (the run id), has {ids}")
    entities: set[str] = set()
    parts: dict[str, list[tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]]] = {}
    names: dict[str, tuple[str, ...]] = {}
    events: list[tuple[int, str, str]] = []
    for chunk in reader.stream(store=stores[0]):
        entity = chunk.entity_path.lstrip("/")
        if entity.startswith("__"):
            continue
        entities.add(entity)
        batch = chunk.to_record_batch()
        columns = batch.schema.names
        if chunk.is_static and _NAMES_COL in columns:
            for row in batch.column(_NAMES_COL).to_pylist():
                if row:
                    names[entity] = tuple(str(n) for n in row)
        if chunk.is_static or chunk.num_rows == 0:
            continue
        t_ns = _times(batch, chunk.num_rows)
        if _SCALARS_COL in columns:
            parts.setdefault(entity, []).append(_scalars(entity, batch, t_ns))
        if _TEXT_COL in columns:
            for t, texts in zip(t_ns.tolist(), batch.column(_TEXT_COL).to_pylist(), strict=True):
                events.extend((t, entity, text) for text in texts or ())
    series: dict[str, Series] = {}
    for entity, pieces in parts.items():
        series.update(_split(entity, pieces, names.get(entity)))
    events.sort(key=lambda e: (e[0], e[1]))
    return RecordingData(
        path=path,
        application_id=stores[0].application_id,
        recording_id=ids[0],
        has_blueprint=has_blueprint,
        entities=frozenset(entities),
        series_by_entity=series,
        events=tuple(events),
    )
