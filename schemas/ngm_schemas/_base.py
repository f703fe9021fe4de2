"""Base classes, shared field types and the schema version of the wire contract."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field
from pydantic_core import PydanticCustomError

SCHEMA_VERSION = 1
"""Version of the wire contract. Bump it on any change a peer on the old version can't read."""

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
"""A float that is neither NaN nor infinite."""

NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
"""A finite float ≥ 0."""

NonNegInt = Annotated[int, Field(ge=0, le=2**63 - 1)]
"""An integer ≥ 0 that fits a signed 64-bit integer (ids, counters, versions)."""


class WireModel(BaseModel):
    """Base of every wire model: immutable, no unknown fields, attribute docstrings as docs.

    Bytes travel as msgpack ``bin``; the JSON form (used only for JSON Schema and debugging)
    is base64.
    """

    model_config = ConfigDict(
        frozen=True,
        extra="forbid",
        use_attribute_docstrings=True,
        ser_json_bytes="base64",
        val_json_bytes="base64",
    )

    def __repr_args__(self) -> Iterator[tuple[str | None, Any]]:
        """Summarise long bytes fields so that logging a message never prints megabytes."""
        for name, value in super().__repr_args__():
            if isinstance(value, bytes) and len(value) > _REPR_BYTES:
                yield name, _BytesSummary(len(value))
            else:
                yield name, value


_REPR_BYTES = 32


class _BytesSummary:
    """Stand-in that reprs as ``<N bytes>``."""

    def __init__(self, size: int) -> None:
        self.size = size

    def __repr__(self) -> str:
        return f"<{self.size} bytes>"


class WireMessage(WireModel):
    """Base of every top-level message: a payload that travels on its own under a key."""

    schema_version: int = SCHEMA_VERSION
    """Wire-contract version of the sender; a receiver rejects any version it does not speak."""


def field_error(field: str, reason: str) -> PydanticCustomError:
    """Build a validation error that names a field, for use in model validators.

    Model validators have no field location of their own; the codec reads ``field`` from the
    error context so that a :class:`~ngm_schemas.errors.SchemaError` still names the field.

    Args:
        field: Field name (or dotted path) relative to the model being validated.
        reason: Why the value is rejected.

    Returns:
        An error to ``raise``.
    """
    return PydanticCustomError(
        "ngm_invalid", "{field}: {reason}", {"field": field, "reason": reason}
    )


def value_error(reason: str) -> PydanticCustomError:
    """Build a validation error for the field being validated (its location names it).

    Args:
        reason: Why the value is rejected.

    Returns:
        An error to ``raise``.
    """
    return PydanticCustomError("ngm_invalid", "{reason}", {"reason": reason})
