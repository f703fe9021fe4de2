"""Rigid poses on the wire: ``Pose4x4``, a validated 4x4 nested list of floats.

Poses are camera-to-world (``T_W_C``) homogeneous matrices in the OpenCV camera convention
(x right, y down, z forward), translation in metres.

Real systems ship rotations that are orthonormal only to a few 1e-4 (poses printed with few
digits, float32 pipelines, quaternions normalised loosely), so the contract accepts rotations
within ``ROTATION_TOL`` of orthonormal and the receiver projects them onto the nearest rotation
with :func:`orthonormalize_pose` before use. Worse ones are refused with the measured error.
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator, BeforeValidator, Field, ValidationInfo

from ._base import value_error

__all__ = [
    "LAST_ROW_TOL",
    "MAX_TRANSLATION_M",
    "ROTATION_TOL",
    "Pose4x4",
    "orthonormalize_pose",
    "pose_from_numpy",
    "pose_to_numpy",
    "rotation_error",
]

LAST_ROW_TOL = 1e-6
"""Largest deviation of the last row from ``[0, 0, 0, 1]``."""

MAX_TRANSLATION_M = 1e5
"""Largest translation of a pose along any axis, metres (100 km): a map's frame is local; a
pose further out is a unit or frame bug (and would overflow the map's integer grids)."""

ROTATION_TOL = 1e-2
"""Largest orthonormality error ``||RᵀR − I||∞`` (largest absolute entry, see
:func:`rotation_error`) accepted for the rotation block of a pose.

Within it a pose is accepted and re-orthonormalised by the receiver (:func:`orthonormalize_pose`:
nearest rotation, translation kept); beyond it the pose is refused with ``INVALID_REQUEST``
naming the field, the measured error and this tolerance. 1e-2 is some 25 times the error seen
in real recordings (about 4e-4, e.g. a Kinect sequence as shipped, whose error the front-end's
own pose composition may double); a matrix further off than that is a bug, not round-off.
"""


def _sci(x: float) -> str:
    return f"{x:.0e}".replace("e-0", "e-")


def rotation_error(R: np.ndarray[Any, Any]) -> float:
    """Orthonormality error of a rotation block: the largest absolute entry of ``RᵀR − I``.

    Args:
        R: A 3x3 matrix (or the 4x4 pose whose upper-left block it is).

    Returns:
        ``max |RᵀR − I|``; 0 for an exact rotation, about ``2ε`` for ``R (I + E)`` with
        symmetric ``E`` of entries ``ε``.
    """
    R = np.asarray(R, dtype=np.float64)[:3, :3]
    return float(np.abs(R.T @ R - np.eye(3)).max())


def orthonormalize_pose(T: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    """The rigid transform nearest to ``T``: rotation projected onto SO(3), translation kept.

    The rotation is the orthogonal polar factor ``U Vᵀ`` of ``R = U Σ Vᵀ`` (the nearest rotation
    in the Frobenius norm), with the sign of the last singular direction chosen so that
    ``det = +1``. The last row becomes exactly ``[0, 0, 0, 1]``.

    Args:
        T: A 4x4 pose whose rotation block has ``det > 0`` (what ``Pose4x4`` guarantees).

    Returns:
        A new float64 4x4 array whose rotation is orthonormal to round-off (about 1e-15).
    """
    T = np.asarray(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    if np.linalg.det(U @ Vt) < 0.0:  # only for det(R) <= 0, which Pose4x4 refuses
        U[:, 2] = -U[:, 2]
    out = np.eye(4)
    out[:3, :3] = U @ Vt
    out[:3, 3] = T[:3, 3]
    return out


def _from_array(value: Any) -> Any:
    return value.tolist() if isinstance(value, np.ndarray) else value


def _owner(info: ValidationInfo) -> str:
    """``" of keyframe <id>"`` when the model holding the pose has a valid ``keyframe_id``."""
    data = getattr(info, "data", None)
    kf = data.get("keyframe_id") if isinstance(data, dict) else None
    return f" of keyframe {kf}" if isinstance(kf, int) else ""


def _check_rigid(rows: list[list[float]], info: ValidationInfo) -> list[list[float]]:
    T = np.asarray(rows, dtype=np.float64)
    if not np.isfinite(T).all():
        raise value_error("pose contains non-finite values")
    if np.abs(T[:3, 3]).max() > MAX_TRANSLATION_M:
        raise value_error(
            f"translation {T[:3, 3].tolist()} m is beyond ±{MAX_TRANSLATION_M:g} m of the "
            "map's origin (a local frame is expected)"
        )
    if np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > LAST_ROW_TOL:
        raise value_error(f"last row must be [0, 0, 0, 1], got {rows[3]}")
    err = rotation_error(T)
    if err > ROTATION_TOL:
        raise value_error(
            f"rotation{_owner(info)} not orthonormal "
            f"(error {err:.3g} > tolerance {_sci(ROTATION_TOL)})"
        )
    det = float(np.linalg.det(T[:3, :3]))
    if det <= 0.0:
        raise value_error(f"rotation is a reflection (det(R) = {det:.3g} <= 0)")
    # The rows are kept as sent (a message is a faithful copy of its payload); the receiver
    # re-orthonormalises where it converts them to its own types (orthonormalize_pose).
    return rows


_Row = Annotated[list[float], Field(min_length=4, max_length=4)]

Pose4x4 = Annotated[
    list[_Row],
    Field(min_length=4, max_length=4),
    BeforeValidator(_from_array),
    AfterValidator(_check_rigid),
]
"""A rigid 4x4 homogeneous transform as nested lists (rows), e.g. ``T_W_C``.

Rules: finite; translation within ``MAX_TRANSLATION_M``; last row ``[0, 0, 0, 1]`` within
``LAST_ROW_TOL``; rotation orthonormal within ``ROTATION_TOL`` (1e-2, measured by
:func:`rotation_error`); ``det(R) > 0``. A 4x4 numpy
array is accepted as input. The value is kept as sent: receivers re-orthonormalise it with
:func:`orthonormalize_pose` before use. A refusal names the field, the measured error and the
tolerance (and the keyframe id when the model has a ``keyframe_id`` field before the pose).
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
