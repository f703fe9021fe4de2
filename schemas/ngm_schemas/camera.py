"""Pinhole camera intrinsics on the wire."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, model_validator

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
    """Principal point x, pixels; within one image width of the image (``[-width, 2 width]``)."""

    cy: FiniteFloat
    """Principal point y, pixels; within one image height of the image (``[-height,
    2 height]``)."""

    width: _Side
    """Image width, pixels."""

    height: _Side
    """Image height, pixels."""

    @model_validator(mode="after")
    def _principal_point_near_the_image(self) -> IntrinsicsMsg:
        # Real cameras (crops included) have it inside or near the image; one far outside is a
        # unit or field mix-up, and projecting with it overflowed the service's pixel maths.
        for name, value, side in (("cx", self.cx, self.width), ("cy", self.cy, self.height)):
            if not -side <= value <= 2 * side:
                raise ValueError(
                    f"{name}: principal point {value:g} lies more than one image size "
                    f"({side} px) outside the image"
                )
        return self
