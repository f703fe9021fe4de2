"""Error codes and the error reply on the wire, and the exceptions of the schema layer."""

from __future__ import annotations

from enum import Enum
from typing import Any

from pydantic import Field

from ._base import WireMessage

__all__ = ["ErrorCode", "ErrorReply", "SchemaError", "UnsupportedVersionError"]


class ErrorCode(str, Enum):
    """Why a request failed; sent in ``ErrorReply.code``. Clients raise one exception per code."""

    INVALID_REQUEST = "INVALID_REQUEST"
    """The payload could not be decoded or failed validation; the message names the field."""

    UNSUPPORTED_VERSION = "UNSUPPORTED_VERSION"
    """The payload's ``schema_version`` is not the one this service speaks."""

    NOT_FOUND = "NOT_FOUND"
    """The thing asked for does not exist (unknown keyframe id, no saved snapshot, ...)."""

    CONFLICT = "CONFLICT"
    """The request contradicts the map's state: an out-of-order graph ``seq``, or a duplicate
    keyframe id with different content."""

    NOT_READY = "NOT_READY"
    """The service is up but cannot answer yet (no map, still loading); retry later."""

    BUSY = "BUSY"
    """A queue is full; back off and retry."""

    TIMEOUT = "TIMEOUT"
    """The service gave up on the request before finishing it."""

    STORAGE_FAILED = "STORAGE_FAILED"
    """The service's data dir could not store the request (disk full, I/O error): it was not
    stored and not acknowledged; the map still answers queries. Retry once space is back."""

    UNAUTHORIZED = "UNAUTHORIZED"
    """The caller may not perform this operation."""

    INTERNAL = "INTERNAL"
    """A bug or unexpected failure in the service; the request may be fine."""


class ErrorReply(WireMessage):
    """The payload of a ``reply_err``: a coded, human-readable failure."""

    code: ErrorCode
    """Machine-readable reason."""

    message: str = Field(max_length=65536)
    """One sentence for humans; for INVALID_REQUEST it names the field and why."""

    details: dict[str, Any] = {}
    """Optional structured context (e.g. ``{"field": "rgb", "errors": [...]}``)."""


class SchemaError(ValueError):
    """A payload could not be decoded or validated.

    Attributes:
        field: Dotted path of the first offending field (``""`` for the payload as a whole).
        reason: Why the first offending field was rejected.
        errors: One ``{"field", "reason", "type"}`` dict per problem found.
        code: The ``ErrorCode`` a service should reply with.
    """

    code: ErrorCode = ErrorCode.INVALID_REQUEST

    def __init__(
        self,
        message: str,
        *,
        field: str = "",
        reason: str = "",
        errors: list[dict[str, Any]] | None = None,
    ) -> None:
        super().__init__(message)
        self.field = field
        self.reason = reason or message
        self.errors: list[dict[str, Any]] = errors or [
            {"field": field, "reason": self.reason, "type": "invalid"}
        ]

    @property
    def message(self) -> str:
        """The full message (``"field: reason; ..."``)."""
        return str(self)

    def to_reply(self) -> ErrorReply:
        """Build the ``ErrorReply`` a service sends back for this error.

        Returns:
            An error reply with this error's code, message and per-field details.
        """
        return ErrorReply(
            code=self.code,
            message=self.message[:65536],
            details={"field": self.field, "errors": self.errors[:20]},
        )


class UnsupportedVersionError(SchemaError):
    """The payload's ``schema_version`` differs from this side's ``SCHEMA_VERSION``.

    Attributes:
        got: The version the payload declared.
        supported: The version this side speaks.
    """

    code: ErrorCode = ErrorCode.UNSUPPORTED_VERSION

    def __init__(self, got: int, supported: int) -> None:
        reason = f"unsupported schema_version {got} (this side speaks {supported})"
        super().__init__(f"schema_version: {reason}", field="schema_version", reason=reason)
        self.got = got
        self.supported = supported
