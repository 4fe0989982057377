"""Small planar geometry helpers shared by the path, control and filter modules."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def wrap_angle(a: ArrayLike) -> FloatArray:
    """Angle(s) wrapped to [-pi, pi)."""
    out: FloatArray = (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi
    return out


def wrap(a: float) -> float:
    """Scalar :func:`wrap_angle`."""
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


def rotate(x: float, y: float, angle_rad: float) -> tuple[float, float]:
    """Rotate the vector (x, y) by ``angle_rad``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return float(c * x - s * y), float(s * x + c * y)
