"""Client library of the Neural Graph Map service (zenoh + numpy + ngm_schemas; no torch).

Example:
    >>> from ngm_client import NgmClient
    >>> ngm = NgmClient.connect("tcp/127.0.0.1:7447")   # doctest: +SKIP
    >>> ngm.wait_until_ready(30)                          # doctest: +SKIP
"""

from ngm_client._ready import warming_note
from ngm_client.client import DEFAULT_ENDPOINT, NgmClient
from ngm_client.errors import (
    NgmBusy,
    NgmConflict,
    NgmError,
    NgmInvalidRequest,
    NgmNotFound,
    NgmNotReady,
    NgmServerError,
    NgmStorageFailed,
    NgmTimeout,
    NgmUnavailable,
    NgmUnsupportedVersion,
)
from ngm_client.results import Mesh, RenderedView, SdfQueryResult, as_intrinsics

__all__ = [
    "DEFAULT_ENDPOINT",
    "Mesh",
    "NgmBusy",
    "NgmClient",
    "NgmConflict",
    "NgmError",
    "NgmInvalidRequest",
    "NgmNotFound",
    "NgmNotReady",
    "NgmServerError",
    "NgmStorageFailed",
    "NgmTimeout",
    "NgmUnavailable",
    "NgmUnsupportedVersion",
    "RenderedView",
    "SdfQueryResult",
    "as_intrinsics",
    "warming_note",
]
