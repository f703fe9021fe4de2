"""Pinhole camera intrinsics on the wire."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from ._base import FiniteFloat, WireModel

__all__ = ["MAX_INTRINSICS_SIDE", "IntrinsicsMsg"]

MAX_INTRINSICS_SIDE = 8192
"""Largest image width or height intrinsics may describe (messages cap images lower)."""

_Side = Annotated[int, Field(ge=1, le=MAX_INTRINSICS_SIDE)]
_Focal = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]


class IntrinsicsMsg(WireModel):
    """Pinhole intrinsics in pixels (OpenCV convention, no distortion) and the image size."""

    fx: _Focal
    """Focal length along x, pixels."""

    fy: _Focal
    """Focal length along y, pixels."""

    cx: FiniteFloat
    """Principal point x, pixels."""

    cy: FiniteFloat
    """Principal point y, pixels."""

    width: _Side
    """Image width, pixels."""

    height: _Side
    """Image height, pixels."""
