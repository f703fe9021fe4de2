"""Rigid poses on the wire: ``Pose4x4``, a validated 4x4 nested list of floats.

Poses are camera-to-world (``T_W_C``) homogeneous matrices in the OpenCV camera convention
(x right, y down, z forward), translation in metres.
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator, BeforeValidator, Field

from ._base import value_error

__all__ = ["LAST_ROW_TOL", "ROTATION_TOL", "Pose4x4", "pose_from_numpy", "pose_to_numpy"]

LAST_ROW_TOL = 1e-6
"""Largest deviation of the last row from ``[0, 0, 0, 1]``."""

ROTATION_TOL = 1e-3
"""Largest ``||RᵀR − I||∞`` accepted for the rotation block."""


def _sci(x: float) -> str:
    return f"{x:.0e}".replace("e-0", "e-")


def _from_array(value: Any) -> Any:
    return value.tolist() if isinstance(value, np.ndarray) else value


def _check_rigid(rows: list[list[float]]) -> list[list[float]]:
    T = np.asarray(rows, dtype=np.float64)
    if not np.isfinite(T).all():
        raise value_error("pose contains non-finite values")
    if np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > LAST_ROW_TOL:
        raise value_error(f"last row must be [0, 0, 0, 1], got {rows[3]}")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ROTATION_TOL:
        raise value_error(f"rotation not orthonormal (error {err:.3g} > {_sci(ROTATION_TOL)})")
    det = float(np.linalg.det(R))
    if det <= 0.0:
        raise value_error(f"rotation is a reflection (det(R) = {det:.3g} <= 0)")
    return rows


_Row = Annotated[list[float], Field(min_length=4, max_length=4)]

Pose4x4 = Annotated[
    list[_Row],
    Field(min_length=4, max_length=4),
    BeforeValidator(_from_array),
    AfterValidator(_check_rigid),
]
"""A rigid 4x4 homogeneous transform as nested lists (rows), e.g. ``T_W_C``.

Rules: finite; last row ``[0, 0, 0, 1]`` within ``LAST_ROW_TOL``; rotation orthonormal within
``ROTATION_TOL``; ``det(R) > 0``. A 4x4 numpy array is accepted as input.
"""


def pose_from_numpy(T: np.ndarray[Any, Any]) -> list[list[float]]:
    """Convert a 4x4 array to the nested-list wire form (not validated until used in a model).

    Args:
        T: A 4x4 array.

    Returns:
        Rows of Python floats.
    """
    return np.asarray(T, dtype=np.float64).tolist()


def pose_to_numpy(rows: list[list[float]]) -> np.ndarray[Any, Any]:
    """Convert a wire pose to a float64 4x4 array.

    Args:
        rows: A ``Pose4x4`` value.

    Returns:
        A new, writable 4x4 float64 array.
    """
    return np.array(rows, dtype=np.float64)
