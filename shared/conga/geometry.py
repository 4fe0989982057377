"""Small planar geometry shared by the path, control, filter and simulation modules.

:class:`Pose2D` is the one planar pose type of the project (a robot's ``x, y, theta``): a NamedTuple,
so it is also the plain ``(x, y, theta)`` triple numpy and the filters take.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
_TWO_PI = 2.0 * math.pi


class Pose2D(NamedTuple):
    """A planar pose: position in metres, heading in radians (counter-clockwise from +x)."""

    x_m: float
    y_m: float
    theta_rad: float


def wrap_angle(a: ArrayLike) -> FloatArray:
    """Angle(s) wrapped to [-pi, pi)."""
    out: FloatArray = (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi
    return out


def wrap(a: float) -> float:
    """Scalar :func:`wrap_angle` (plain floats: hot in every control step)."""
    return (float(a) + math.pi) % _TWO_PI - math.pi


def rotate(x: float, y: float, angle_rad: float) -> tuple[float, float]:
    """Rotate the vector (x, y) by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return c * x - s * y, s * x + c * y
