"""The client's one exception family; every failure of a call raises one of these.

``NgmError``
  - ``NgmUnavailable``: no service answered (no queryable, service down, router unreachable).
  - ``NgmTimeout``: the service, or Zenoh, gave up waiting.
  - ``NgmInvalidRequest``: the request was rejected (the message names the field);
    ``NgmUnsupportedVersion`` is the schema-version case.
  - ``NgmNotFound``, ``NgmConflict``: the request contradicts the map's state.
  - ``NgmBusy``: a queue of the service is full; back off and retry.
  - ``NgmNotReady``: the service cannot answer yet (e.g. shutting down, no data dir); retry.
  - ``NgmServerError``: a bug or unexpected failure in the service (also UNAUTHORIZED).
"""

from __future__ import annotations

from typing import Any

from ngm_schemas import ErrorCode, ErrorReply


class NgmError(Exception):
    """Base of every error raised by ``ngm_client``.

    Attributes:
        code: The service's ``ErrorCode``, or None for failures seen on the client side.
        details: Structured context from the service's ``ErrorReply``.
    """

    def __init__(
        self, message: str, *, code: ErrorCode | None = None, details: dict[str, Any] | None = None
    ) -> None:
        super().__init__(message)
        self.code = code
        self.details: dict[str, Any] = details or {}


class NgmUnavailable(NgmError):
    """No service answered the request."""


class NgmTimeout(NgmError):
    """The request timed out (in the service or in Zenoh)."""


class NgmInvalidRequest(NgmError):
    """The service rejected the request's content; the message names the field and why."""


class NgmUnsupportedVersion(NgmInvalidRequest):
    """Client and service speak different wire-schema versions."""


class NgmNotFound(NgmError):
    """The thing asked for does not exist in the map."""


class NgmConflict(NgmError):
    """The request contradicts the map's state."""


class NgmBusy(NgmError):
    """A queue of the service is full; retry after a back-off."""


class NgmStorageFailed(NgmBusy):
    """The service could not store the request in its data dir (disk full, I/O error): it
    was not stored or acknowledged. Retried like BUSY; the map still answers queries."""


class NgmNotReady(NgmError):
    """The service is up but cannot serve the request yet."""


class NgmServerError(NgmError):
    """The service failed unexpectedly (or refused the caller)."""


_BY_CODE: dict[ErrorCode, type[NgmError]] = {
    ErrorCode.INVALID_REQUEST: NgmInvalidRequest,
    ErrorCode.UNSUPPORTED_VERSION: NgmUnsupportedVersion,
    ErrorCode.NOT_FOUND: NgmNotFound,
    ErrorCode.CONFLICT: NgmConflict,
    ErrorCode.NOT_READY: NgmNotReady,
    ErrorCode.BUSY: NgmBusy,
    ErrorCode.TIMEOUT: NgmTimeout,
    ErrorCode.STORAGE_FAILED: NgmStorageFailed,
    ErrorCode.UNAUTHORIZED: NgmServerError,
    ErrorCode.INTERNAL: NgmServerError,
}


def error_from_reply(reply: ErrorReply, key: str) -> NgmError:
    """The exception for a service's ``ErrorReply``.

    Args:
        reply: The decoded error reply.
        key: The key expression that was queried (for the message).

    Returns:
        An instance of the matching ``NgmError`` subclass.
    """
    cls = _BY_CODE.get(reply.code, NgmServerError)
    return cls(
        f"{key}: {reply.code.value}: {reply.message}", code=reply.code, details=dict(reply.details)
    )
