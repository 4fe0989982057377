"""The state the coordinator core's parts share (declared once, for the type checker and readers).

:class:`~conga.coordinator.core.CoordinatorCore` is assembled from :mod:`.roster` (who is in the
line), :mod:`.route` (the path: projection, turns, obstacles, keeping road ahead) and its own
per-frame sequence; each part reads and writes the fields declared here.
"""

from __future__ import annotations

from conga.coordinator import membership as mb
from conga.coordinator import outbox
from conga.coordinator.config import CoordinatorConfig
from conga.coordinator.measured import Measured
from conga.coordinator.obstacles import Obstacles
from conga.coordinator.pace import LinePace
from conga.coordinator.restore import Resume
from conga.coordinator.teleop import TeleopIntake
from conga.events import Event
from conga.messages import Frame, RobotState
from conga.path import Path
from conga.propagation import PropagationState

NS_PER_S = 1_000_000_000
EMPTY = PropagationState(order=(), s_ref_m=(), offset_m=(), u_ref_mps=())


class CoreState:
    """Fields of one fleet's coordinator (see the parts for what each does with them)."""

    def __init__(self, cfg: CoordinatorConfig, path: Path, *, epoch: int) -> None:
        self.cfg = cfg
        self.epoch = epoch
        self._path = path
        self._path_id = 0
        self._path_announced = path  # the path the newest frame output was computed on
        self._after_due = False  # after_frame() has work for the next frame
        self._next_stamp_ns = 0  # the next frame's expected stamp (the newest one + its interval)
        self._path_out = outbox.PathOut(cfg.sample_step_m)
        self._known = frozenset(cfg.robot_ids)
        self._prop = EMPTY
        self._s_meas: dict[str, float] = {}
        self._meas = Measured(cfg)
        self._order: tuple[str, ...] = ()
        self._states: dict[str, RobotState] = {}
        self._speed_mps = cfg.speed_mps
        self._pace = LinePace(cfg)
        self._stopped = False
        self._estop = False
        self._teleop = TeleopIntake()
        self._frame: Frame | None = None
        self._last_stamp_ns: int | None = None
        self._first_stamp_ns: int | None = None
        self._now_ns = 0  # the core's own clock (frame stamps carried across source restarts)
        self._raw_now_ns = 0  # the newest frame's own stamp
        self._stream: tuple[str, int] | None = None  # the frames' (source, epoch)
        self._clock_offset_ns = 0
        self._dropped: dict[str, int] = {}
        self._ref_seq = 0
        self._path_seq = 0
        self._roster_seq = 0
        self._path_dirty = True
        self._roster_dirty = True
        self._path_sent_ns: int | None = None
        self._roster_sent_ns: int | None = None
        self._events: list[Event] = []
        # --- membership and faults ---
        self._alive: dict[str, bool] = {}
        self._alive_events: list[tuple[str, bool]] = []
        self._lost_reason: dict[str, str] = {}
        self._waiting: set[str] = set()
        self._joining: set[str] = set()
        self._hold_pose: dict[str, tuple[float, float, float]] = {}
        self._stuck = mb.StuckWatch(move_m=cfg.stuck_move_m, stuck_ns=round(cfg.stuck_s * NS_PER_S))
        self._obstacles = Obstacles(cfg)
        self._capped: frozenset[str] = frozenset()
        self._on_reference_since: dict[str, int] = {}
        self._resume: Resume | None = None

    @property
    def v_cmd_mps(self) -> float:
        """The commanded line speed (0 while the operator has stopped the line)."""
        return 0.0 if self._stopped else self._speed_mps

    @property
    def s_reference_m(self) -> dict[str, float]:
        return dict(zip(self._prop.order, self._prop.s_ref_m, strict=True))

    def _drop(self, reason: str) -> None:
        self._dropped[reason] = self._dropped.get(reason, 0) + 1
