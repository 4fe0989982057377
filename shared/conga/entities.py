"""Rerun entity paths of a run's recording: built only by these helpers (pure, no rerun import).

Every process of a run logs into one recording (the run id); the services-side writer
(:mod:`services.telemetry`) takes its paths from here, and so do the report and the tests::

    world                              view coordinates (static)
    world/ground                       ground plane (static)
    world/path                         the shared path, LineStrips3D
    world/robots/<id>/truth            robot box (static) moved by Transform3D (mocap_sim only)
    world/robots/<id>/trail            bounded ground-truth trail, LineStrips3D
    world/robots/<id>/measured         measured pose, Arrows3D
    world/robots/<id>/reference        reference pose, Arrows3D
    robots/<id>/truth                  Scalars x, y, theta (m, m, rad): mocap_sim's ground truth
    robots/<id>/measured               Scalars x, y, theta: the localisation's measurement
    robots/<id>/reference              Scalars x, y, theta, s (m, m, rad, m)
    robots/<id>/s_measured             Scalars, measured arc length (coordinator)
    robots/<id>/errors                 Scalars e1, e2, e3 (m, m, rad)
    robots/<id>/cmd/u|omega            Scalars (m/s, rad/s)
    spacing/<id>                       Scalars, gap to the robot ahead (m)
    fleet/v_cmd, fleet/v_line          Scalars, commanded and line speed (m/s)
    latency/pose_to_cmd_ms             Scalars, frame published -> command at the base (mocap_sim)
    localisation/rate_hz, age_ms       Scalars, the localisation bridge's frame rate and frame age
    meta/deadline_misses, meta/...     Scalars, counters logged at the end of a run
    events/<category>                  TextLog (categories: :mod:`conga.events`)
    meta/process/<process>             AnyValues (static): which processes contributed

A group of series logged together (truth, measured, reference, errors) is one entity with several
scalars per row, named by a static ``SeriesLines`` (one Rerun chunk per flush instead of one per
series); :func:`robot_series` names each series of it (``robots/<id>/truth/x``), as the readers
of a recording see it. The map's shapes are decimated (10 Hz of frame time); every scalar is at
the frame rate.
"""

from __future__ import annotations

import re
from typing import Final, Literal

WorldLeaf = Literal["truth", "trail", "measured", "reference"]
SeriesGroup = Literal["truth", "measured", "reference", "errors", "cmd"]

WORLD: Final = "world"
GROUND: Final = "world/ground"
PATH: Final = "world/path"
V_CMD: Final = "fleet/v_cmd"
V_LINE: Final = "fleet/v_line"
LATENCY: Final = "latency/pose_to_cmd_ms"
LOC_RATE: Final = "localisation/rate_hz"
LOC_AGE: Final = "localisation/age_ms"
DEADLINE_MISSES: Final = "meta/deadline_misses"
LOST_COMMANDS: Final = "meta/lost_commands"
PROCESS_PREFIX: Final = "meta/process/"
EVENTS_PREFIX: Final = "events/"
SPACING_PREFIX: Final = "spacing/"

_PART_RE: Final = re.compile(r"[A-Za-z0-9_\-]+")


class EntityError(ValueError):
    """A name that cannot be part of an entity path."""


def part(name: str, what: str) -> str:
    """``name`` if it is usable as one entity path part (letters, digits, '_' or '-')."""
    if not _PART_RE.fullmatch(name):
        raise EntityError(
            f"{what} {name!r} is not usable in an entity path; use letters, digits, '_' or '-'"
        )
    return name


def check(entity: str) -> str:
    """``entity`` if every part of it is usable."""
    for p in entity.split("/"):
        part(p, f"entity {entity!r} part")
    return entity


def world_robot(robot_id: str, leaf: WorldLeaf) -> str:
    return f"world/robots/{part(robot_id, 'robot id')}/{leaf}"


def robot_series(robot_id: str, group: SeriesGroup, name: str) -> str:
    return f"robots/{part(robot_id, 'robot id')}/{group}/{part(name, 'series name')}"


def robot_group(robot_id: str, group: SeriesGroup) -> str:
    """The parent of a robot's series of one group (a view's origin)."""
    return f"robots/{part(robot_id, 'robot id')}/{group}"


def s_measured(robot_id: str) -> str:
    return f"robots/{part(robot_id, 'robot id')}/s_measured"


def spacing(robot_id: str) -> str:
    return f"{SPACING_PREFIX}{part(robot_id, 'robot id')}"


def event(category: str) -> str:
    return f"{EVENTS_PREFIX}{part(category, 'event category')}"


def process(name: str) -> str:
    return f"{PROCESS_PREFIX}{part(name, 'process name')}"


def robot_of_spacing(entity: str) -> str | None:
    """The robot of a ``spacing/<id>`` entity (None for any other entity)."""
    if entity.startswith(SPACING_PREFIX) and _PART_RE.fullmatch(entity[len(SPACING_PREFIX) :]):
        return entity[len(SPACING_PREFIX) :]
    return None
