"""Encoding and decoding of wire models as msgpack.

A payload is the msgpack map of ``model.model_dump()`` (python mode). Bytes are msgpack ``bin``,
so an ``NDArrayMsg`` is ``{dtype: str, shape: [int], data: bin}``. Decoding is defensive: every
msgpack container and string has a size limit, extension types are refused, the schema version
is checked before anything else is validated, and every failure is a :class:`SchemaError`.
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack
from pydantic import BaseModel, ValidationError

from ._base import SCHEMA_VERSION
from .arrays import MAX_ARRAY_BYTES
from .errors import SchemaError, UnsupportedVersionError
from .ingest import MAX_GRAPH_EDGES, MAX_GRAPH_POSES

__all__ = [
    "ENCODING",
    "MAX_LIST_LEN",
    "MAX_MAP_LEN",
    "MAX_PAYLOAD_BYTES",
    "MAX_STR_LEN",
    "decode",
    "encode",
    "schema_error_from",
]

ENCODING = "application/msgpack"
"""Zenoh encoding string of every NGM payload (also of error replies, unlike zenoh's own)."""

MAX_PAYLOAD_BYTES = 2 * MAX_ARRAY_BYTES
"""Largest payload ``decode`` accepts (512 MiB)."""

MAX_STR_LEN = 1024 * 1024
"""Longest msgpack string."""

MAX_LIST_LEN = max(MAX_GRAPH_POSES, MAX_GRAPH_EDGES)
"""Longest msgpack array (graph updates carry the longest lists)."""

MAX_MAP_LEN = 10_000
"""Most entries in one msgpack map."""

_MAX_REPORTED = 5

M = TypeVar("M", bound=BaseModel)


def encode(model: BaseModel) -> bytes:
    """Serialise a wire model to msgpack.

    Args:
        model: Any wire model, usually a top-level message.

    Returns:
        The payload bytes. Fields a message lists in ``OMIT_IF_NONE`` are left out while
        None, so that a message not using a newer optional field reads as before.
    """
    omitted = {n for n in getattr(model, "OMIT_IF_NONE", ()) if getattr(model, n) is None}
    return msgpack.packb(model.model_dump(mode="python", exclude=omitted), use_bin_type=True)


def _refuse_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"msgpack extension type {code} is not allowed")


def _unpack(data: bytes) -> Any:
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            ext_hook=_refuse_ext,
            max_bin_len=MAX_ARRAY_BYTES,
            max_str_len=MAX_STR_LEN,
            max_array_len=MAX_LIST_LEN,
            max_map_len=MAX_MAP_LEN,
            max_ext_len=0,
        )
    except (msgpack.UnpackException, ValueError, TypeError, OverflowError) as exc:
        # ExtraData, OutOfData (truncated), FormatError, StackError and limit errors all land
        # here; the detail is kept short because it may quote hostile input.
        detail = f"{type(exc).__name__}: {str(exc)[:120]}".rstrip(": ")
        reason = f"not valid msgpack ({detail})"
        raise SchemaError(f"payload: {reason}", reason=reason) from None


def _check_version(obj: dict[str, Any]) -> None:
    if "schema_version" not in obj:
        raise SchemaError("schema_version: missing", field="schema_version", reason="missing")
    version = obj["schema_version"]
    if type(version) is not int:
        reason = f"expected an integer, got {type(version).__name__}"
        raise SchemaError(f"schema_version: {reason}", field="schema_version", reason=reason)
    if version != SCHEMA_VERSION:
        raise UnsupportedVersionError(version, SCHEMA_VERSION)


def schema_error_from(exc: ValidationError) -> SchemaError:
    """Turn a pydantic ``ValidationError`` into a ``SchemaError`` that names fields.

    Args:
        exc: The pydantic error.

    Returns:
        A ``SchemaError`` whose message is ``"path: reason; ..."`` for the first few problems.
    """
    errors: list[dict[str, Any]] = []
    for err in exc.errors(include_url=False, include_input=False):
        path = [str(part) for part in err["loc"]]
        reason = err["msg"]
        ctx = err.get("ctx") or {}
        if "reason" in ctx:
            reason = str(ctx["reason"])
            if "field" in ctx:
                path.append(str(ctx["field"]))
        errors.append({"field": ".".join(path), "reason": reason, "type": err["type"]})
    if not errors:  # pragma: no cover - pydantic always reports at least one error
        errors.append({"field": "", "reason": str(exc), "type": "invalid"})
    parts = [f"{e['field']}: {e['reason']}" if e["field"] else e["reason"] for e in errors]
    message = "; ".join(parts[:_MAX_REPORTED])
    if len(parts) > _MAX_REPORTED:
        message += f"; and {len(parts) - _MAX_REPORTED} more"
    return SchemaError(message, field=errors[0]["field"], reason=errors[0]["reason"], errors=errors)


def decode(data: bytes, model_cls: type[M], *, allow_empty: bool = False) -> M:
    """Parse and validate a msgpack payload as ``model_cls``.

    Args:
        data: The payload (a ``bytearray`` or ``memoryview`` is copied to ``bytes``).
        model_cls: The expected wire model.
        allow_empty: Treat an empty payload as ``model_cls()`` (for ``StatusRequest`` and
            ``AdminRequest``, which may be sent without a payload).

    Returns:
        The validated model.

    Raises:
        UnsupportedVersionError: If ``schema_version`` is not ``SCHEMA_VERSION``.
        SchemaError: If the payload is not bytes, is empty, too large, not msgpack, not a map,
            or fails validation; the message names the field and the reason.
    """
    if isinstance(data, (bytearray, memoryview)):
        data = bytes(data)
    if not isinstance(data, bytes):
        reason = f"expected bytes, got {type(data).__name__}"
        raise SchemaError(f"payload: {reason}", reason=reason)
    if not data and not allow_empty:
        raise SchemaError("payload: empty", reason="empty")
    if len(data) > MAX_PAYLOAD_BYTES:
        reason = f"{len(data)} bytes exceed the limit of {MAX_PAYLOAD_BYTES}"
        raise SchemaError(f"payload: {reason}", reason=reason)
    if not data:
        obj: Any = {}
    else:
        obj = _unpack(data)
        if not isinstance(obj, dict):
            reason = f"expected a msgpack map, got {type(obj).__name__}"
            raise SchemaError(f"payload: {reason}", reason=reason)
        if "schema_version" in model_cls.model_fields:
            _check_version(obj)
    try:
        return model_cls.model_validate(obj)
    except ValidationError as exc:
        raise schema_error_from(exc) from None
