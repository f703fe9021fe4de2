"""Numpy arrays on the wire: ``NDArrayMsg`` and per-field constraints (``ArraySpec``).

An array travels as ``{dtype, shape, data}``: a numpy dtype string, the shape, and the raw
little-endian C-order bytes. Nothing is ever pickled. Sizes are checked from the declared shape
with Python integers before anything is allocated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import Field, GetCoreSchemaHandler, GetJsonSchemaHandler, model_validator
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import CoreSchema, core_schema

from ._base import NonNegInt, WireModel, field_error, value_error
from .pose import Pose4x4, pose_from_numpy, pose_to_numpy

__all__ = [
    "ALLOWED_DTYPES",
    "MAX_ARRAY_BYTES",
    "MAX_NDIM",
    "ArraySpec",
    "NDArrayMsg",
    "Pose4x4",
    "pose_from_numpy",
    "pose_to_numpy",
]

ALLOWED_DTYPES: frozenset[str] = frozenset(
    {"|b1", "|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8"}
)
"""Dtype strings (``np.dtype(...).str``, little-endian) that may travel on the wire."""

MAX_NDIM = 4
"""Most dimensions an array may have."""

MAX_ARRAY_BYTES = 256 * 1024 * 1024
"""Hard cap on the bytes of one array (256 MiB)."""


def _dtype_name(dtype: str) -> str:
    return np.dtype(dtype).name


def _fmt_shape(dims: list[Any] | tuple[Any, ...]) -> str:
    text = ", ".join("N" if d is None else str(d) for d in dims)
    return f"({text},)" if len(dims) == 1 else f"({text})"


class NDArrayMsg(WireModel):
    """A numpy array as ``{dtype, shape, data}`` with raw little-endian C-order bytes."""

    dtype: str = Field(max_length=8)
    """Numpy dtype string, one of ``ALLOWED_DTYPES`` (e.g. ``"<f4"``, ``"|u1"``, ``"<u2"``)."""

    shape: list[NonNegInt] = Field(max_length=MAX_NDIM)
    """Array shape; every dimension ≥ 0, at most ``MAX_NDIM`` dimensions."""

    data: bytes = Field(max_length=MAX_ARRAY_BYTES)
    """Raw bytes: exactly ``prod(shape) * itemsize`` of them."""

    @model_validator(mode="after")
    def _check_size(self) -> NDArrayMsg:
        if self.dtype not in ALLOWED_DTYPES:
            raise field_error("dtype", f"unsupported dtype {self.dtype!r}")
        # Python ints: a huge declared shape cannot overflow, and nothing is allocated here.
        declared = math.prod(self.shape) * np.dtype(self.dtype).itemsize
        if declared > MAX_ARRAY_BYTES:
            raise field_error(
                "shape",
                f"declared size {declared} bytes exceeds the limit of {MAX_ARRAY_BYTES} bytes",
            )
        if len(self.data) != declared:
            raise field_error(
                "data",
                f"{len(self.data)} bytes do not match shape {_fmt_shape(self.shape)} "
                f"of {self.dtype} ({declared} bytes)",
            )
        return self

    @classmethod
    def from_numpy(cls, arr: np.ndarray[Any, Any]) -> NDArrayMsg:
        """Pack an array, converting it to little-endian C order.

        Args:
            arr: A boolean, integer or floating array.

        Returns:
            The wire form of ``arr`` (its bytes are copied).

        Raises:
            ValueError: If the dtype cannot travel (object, string, complex, structured, ...).
        """
        arr = np.asarray(arr)
        target = arr.dtype.newbyteorder("<") if arr.dtype.kind in "biuf" else arr.dtype
        if target.str not in ALLOWED_DTYPES:
            raise ValueError(f"dtype {arr.dtype} cannot travel on the wire")
        arr = arr.astype(target, copy=False)
        return cls(dtype=target.str, shape=list(arr.shape), data=arr.tobytes(order="C"))

    def to_numpy(self) -> np.ndarray[Any, Any]:
        """Return a read-only array view over ``data`` with the declared shape and dtype.

        Returns:
            A zero-copy, read-only array; copy it before writing to it.
        """
        return np.frombuffer(self.data, dtype=np.dtype(self.dtype)).reshape(self.shape)


def _coerce_ndarray(value: Any) -> Any:
    """Accept a numpy array wherever an ``NDArrayMsg`` is expected (dtype is kept as is)."""
    return NDArrayMsg.from_numpy(value) if isinstance(value, np.ndarray) else value


@dataclass(frozen=True)
class ArraySpec:
    """Constraints for an ``NDArrayMsg`` field, used as ``Annotated[NDArrayMsg, ArraySpec(...)]``.

    Errors name the field through its location, e.g. ``points: expected shape (N, 3), got
    (10, 2)``. A field so annotated also accepts a numpy array, converted without any cast.

    Attributes:
        dtypes: Allowed dtype strings, e.g. ``("<f4",)``.
        shape: Expected shape; an int is a fixed size, ``None`` or a name (``"H"``) is free.
            ``None`` means any number of dimensions.
        finite: Reject NaN and infinities (floating dtypes only).
        min_value: Reject values below this (floating dtypes only).
        min_len: Least size of the first dimension.
        max_len: Largest size of the first dimension.
        max_elems: Largest number of elements.
    """

    dtypes: tuple[str, ...]
    shape: tuple[int | str | None, ...] | None = None
    finite: bool = False
    min_value: float | None = None
    min_len: int | None = None
    max_len: int | None = None
    max_elems: int | None = None

    def __post_init__(self) -> None:
        unknown = set(self.dtypes) - ALLOWED_DTYPES
        if unknown or not self.dtypes:
            raise ValueError(
                f"ArraySpec dtypes must be a non-empty subset of ALLOWED_DTYPES: {unknown}"
            )

    def __get_pydantic_core_schema__(
        self, source: Any, handler: GetCoreSchemaHandler
    ) -> CoreSchema:
        checked = core_schema.no_info_after_validator_function(self.check, handler(source))
        return core_schema.no_info_before_validator_function(_coerce_ndarray, checked)

    def __get_pydantic_json_schema__(
        self, schema: CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        json_schema = handler(schema)
        spec: dict[str, Any] = {"dtypes": list(self.dtypes)}
        if self.shape is not None:
            spec["shape"] = [d if isinstance(d, int) else (d or "N") for d in self.shape]
        for key in ("finite", "min_value", "min_len", "max_len", "max_elems"):
            if getattr(self, key) not in (None, False):
                spec[key] = getattr(self, key)
        json_schema["x-ndarray"] = spec
        return json_schema

    def check(self, msg: NDArrayMsg) -> NDArrayMsg:
        """Validate ``msg`` against this spec.

        Args:
            msg: An already size-checked array message.

        Returns:
            ``msg`` unchanged.

        Raises:
            PydanticCustomError: Naming the rule that failed; pydantic adds the field location.
        """
        if msg.dtype not in self.dtypes:
            wanted = " or ".join(_dtype_name(d) for d in self.dtypes)
            raise value_error(f"expected dtype {wanted}, got {msg.dtype}")
        shape = msg.shape
        if self.shape is not None and (
            len(shape) != len(self.shape)
            or any(isinstance(e, int) and e != d for e, d in zip(self.shape, shape, strict=True))
        ):
            raise value_error(f"expected shape {_fmt_shape(self.shape)}, got {_fmt_shape(shape)}")
        length = shape[0] if shape else 1
        if self.min_len is not None and length < self.min_len:
            raise value_error(f"length {length} is below the minimum {self.min_len}")
        if self.max_len is not None and length > self.max_len:
            raise value_error(f"length {length} exceeds the maximum {self.max_len}")
        if self.max_elems is not None and math.prod(shape) > self.max_elems:
            raise value_error(f"{math.prod(shape)} elements exceed the maximum {self.max_elems}")
        if np.dtype(msg.dtype).kind == "f" and (self.finite or self.min_value is not None):
            self._check_values(msg.to_numpy())
        return msg

    def _check_values(self, arr: np.ndarray[Any, Any]) -> None:
        if self.finite:
            bad = arr.size - int(np.count_nonzero(np.isfinite(arr)))
            if bad:
                raise value_error(f"contains {bad} non-finite values (NaN or inf)")
        if self.min_value is not None:
            below = int(np.count_nonzero(arr < self.min_value))
            if below:
                raise value_error(f"contains {below} values below {self.min_value}")
