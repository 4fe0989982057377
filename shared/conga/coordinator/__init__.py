"""The coordinator's logic without I/O: the shared path, the roster, reference propagation,
teleop, estop and faults (:class:`~conga.coordinator.core.CoordinatorCore`), used by the
coordinator service and by every in-process fleet runner."""

from conga.coordinator.config import CoordinatorConfig, CoordinatorError
from conga.coordinator.core import CoordinatorCore, FrameOutput

__all__ = ["CoordinatorConfig", "CoordinatorCore", "CoordinatorError", "FrameOutput"]
