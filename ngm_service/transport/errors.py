"""The one table from exceptions to wire error codes, and ``to_error_reply``."""

from __future__ import annotations

import logging

from ngm_schemas import ErrorCode, ErrorReply, SchemaError
from ngm_service.core.errors import (
    Conflict,
    DeadlineExceeded,
    InvalidInput,
    NotReady,
    Overloaded,
    StorageFailed,
    UnknownKeyframe,
)

logger = logging.getLogger(__name__)

ERROR_CODES: tuple[tuple[type[Exception], ErrorCode], ...] = (
    (InvalidInput, ErrorCode.INVALID_REQUEST),
    (UnknownKeyframe, ErrorCode.NOT_FOUND),
    (Conflict, ErrorCode.CONFLICT),
    (NotReady, ErrorCode.NOT_READY),
    (Overloaded, ErrorCode.BUSY),
    (DeadlineExceeded, ErrorCode.TIMEOUT),
    (StorageFailed, ErrorCode.STORAGE_FAILED),
)
"""Domain exception -> code, first match wins; anything else is INTERNAL."""


def code_of(exc: BaseException) -> ErrorCode:
    """The wire code of an exception.

    Args:
        exc: Any exception raised while serving a request.

    Returns:
        Its ``ErrorCode`` (``INTERNAL`` when the table has no entry).
    """
    if isinstance(exc, SchemaError):
        return exc.code
    for exc_type, code in ERROR_CODES:
        if isinstance(exc, exc_type):
            return code
    return ErrorCode.INTERNAL


def to_error_reply(exc: BaseException, *, key: str = "") -> ErrorReply:
    """Build the ``ErrorReply`` for an exception (internal errors are logged with a traceback).

    Args:
        exc: The exception.
        key: Key expression of the request, for the log.

    Returns:
        The reply to send with ``reply_err``.
    """
    if isinstance(exc, SchemaError):
        return exc.to_reply()
    code = code_of(exc)
    if code is ErrorCode.INTERNAL:
        logger.error("internal error serving %s", key, exc_info=exc)
        message = f"internal error ({type(exc).__name__}: {str(exc)[:500]})"
        return ErrorReply(code=code, message=message, details={"type": type(exc).__name__})
    return ErrorReply(code=code, message=str(exc)[:65536] or type(exc).__name__)
