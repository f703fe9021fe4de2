"""The only module of ``ngm_client`` that calls Zenoh: sessions, requests, error mapping."""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from ngm_client._identity import ServiceIdentity
from ngm_client.errors import NgmServerError, NgmTimeout, NgmUnavailable, error_from_reply
from ngm_schemas import ENCODING, ErrorReply, SchemaError, decode

logger = logging.getLogger(__name__)

PRIORITY_QUERY = zenoh.Priority.INTERACTIVE_HIGH
"""SDF queries: ahead of bulk traffic (notes/zenoh.md §3.3)."""
PRIORITY_INGEST = zenoh.Priority.DATA
"""Keyframes, graph updates, status."""
PRIORITY_BULK = zenoh.Priority.DATA_LOW
"""Mesh, render, save: big replies that must not delay queries."""


def security_settings(
    *,
    user: str | None = None,
    password: str | None = None,
    root_ca_certificate: str | None = None,
    connect_certificate: str | None = None,
    connect_private_key: str | None = None,
) -> dict[str, Any]:
    """Zenoh keys for user/password authentication and TLS (docs/deployment.md).

    Args:
        user: ``usrpwd`` user (with ``password``).
        password: Its password.
        root_ca_certificate: PEM file of the CA that signed the router's certificate
            (needed for ``tls/`` endpoints).
        connect_certificate: PEM certificate for mutual TLS (with ``connect_private_key``).
        connect_private_key: PEM key of ``connect_certificate``.

    Returns:
        ``{zenoh key: value}``; empty when nothing is set.

    Raises:
        ValueError: ``user`` without ``password`` (or the reverse), or half a key pair.
    """
    if (user is None) != (password is None):
        raise ValueError("set user and password together")
    if (connect_certificate is None) != (connect_private_key is None):
        raise ValueError("set connect_certificate and connect_private_key together")
    out: dict[str, Any] = {}
    if user is not None:
        out["transport/auth/usrpwd/user"] = user
        out["transport/auth/usrpwd/password"] = password
    tls = {
        "root_ca_certificate": root_ca_certificate,
        "connect_certificate": connect_certificate,
        "connect_private_key": connect_private_key,
    }
    for name, value in tls.items():
        if value is not None:
            out[f"transport/link/tls/{name}"] = str(value)
    return out


def client_config(
    endpoints: Sequence[str], connect_timeout_s: float, extra: dict[str, Any] | None = None
) -> zenoh.Config:
    """A hermetic client config: no scouting, no listening, waits for the router.

    Args:
        endpoints: Router endpoints, e.g. ``["tcp/127.0.0.1:7447"]``.
        connect_timeout_s: How long ``open`` waits for a router (retrying every 0.1-0.25 s).
        extra: More settings, e.g. from ``security_settings``.

    Returns:
        The config.
    """
    cfg = zenoh.Config()
    settings: dict[str, Any] = {
        "mode": "client",
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "listen/endpoints": [],
        "connect/endpoints": list(endpoints),
        "connect/timeout_ms": max(1, int(connect_timeout_s * 1000)),
        # a router that comes up (a service starting) or back is found within 0.25 s
        "connect/retry": {
            "period_init_ms": 100,
            "period_max_ms": 250,
            "period_increase_factor": 2,
        },
    }
    settings.update(extra or {})
    for key, value in settings.items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def open_session(
    endpoints: Sequence[str], connect_timeout_s: float, extra: dict[str, Any] | None = None
) -> zenoh.Session:
    """Open a client session to a router.

    Raises:
        NgmUnavailable: No router accepted the connection within ``connect_timeout_s`` (also
            when it refused the credentials or the TLS handshake failed).
    """
    try:
        return zenoh.open(client_config(endpoints, connect_timeout_s, extra))
    except zenoh.ZError as exc:
        raise NgmUnavailable(f"cannot reach a Zenoh router at {list(endpoints)}: {exc}") from None


def request(
    session: zenoh.Session,
    key: str,
    payload: bytes,
    *,
    timeout_s: float,
    priority: zenoh.Priority,
    identity: ServiceIdentity | None = None,
) -> bytes:
    """One query, one answer: the reply's payload, or the matching ``NgmError``.

    Args:
        session: Open session.
        key: Key expression of the endpoint.
        payload: Encoded request.
        timeout_s: Longest wait for the reply.
        priority: Zenoh priority of the query (its reply inherits it).
        identity: Accept only the reply of this service's session (others are refused
            with a warning); None accepts the first reply.

    Returns:
        The reply payload.

    Raises:
        NgmUnavailable: No reply at all (no service, or it died), or only replies of
            other sessions than ``identity``'s.
        NgmTimeout: Zenoh's own timeout.
        NgmError: The service's error reply, mapped by code.
    """
    expected = None if identity is None else identity.expected(min(timeout_s, 5.0))
    refused = 0
    reply = None
    try:
        replies = session.get(
            key,
            payload=payload,
            encoding=ENCODING,
            timeout=timeout_s,
            priority=priority,
            congestion_control=zenoh.CongestionControl.BLOCK,
            consolidation=zenoh.ConsolidationMode.NONE,
            # every matching queryable gets it: BEST_MATCHING may stick to an impostor's,
            # and the service's own reply would then never come
            target=zenoh.QueryTarget.ALL,
        )
        for candidate in replies:
            replier = candidate.replier_id
            if (
                identity is not None
                and replier is not None
                and str(replier.zid) != expected
                and not _zenoh_error(candidate)
            ):
                identity.refused(key, str(replier.zid))
                refused += 1
                continue
            reply = candidate
            break
    except zenoh.ZError as exc:
        raise NgmUnavailable(f"{key}: {exc}") from None
    if reply is not None and refused and _zenoh_error(reply):
        reply = None  # other sessions answered, the service never did: not a slow service
    if reply is None:
        if identity is not None and expected is not None:
            identity.forget(expected)  # restarted with a new session id? discover again
        others = f" (refused {refused} replies of other sessions)" if refused else ""
        hint = "" if expected is None else " (gone, or the router's access control denies it)"
        raise NgmUnavailable(f"{key}: no service answered{hint}{others}")
    if reply.ok is not None:
        return reply.ok.payload.to_bytes()
    err = reply.err
    if str(err.encoding) == ENCODING:
        try:
            error_reply = decode(err.payload.to_bytes(), ErrorReply)
        except SchemaError as exc:
            raise NgmServerError(f"{key}: unreadable error reply ({exc})") from None
        raise error_from_reply(error_reply, key) from None
    raise NgmTimeout(f"{key}: {err.payload.to_string()[:200]} after {timeout_s:.3g} s") from None


def _zenoh_error(reply: zenoh.Reply) -> bool:
    """An error Zenoh itself made (its query timeout), not a service's answer: it carries no
    ``ErrorReply`` and may name the router that timed the query out as its replier."""
    return reply.err is not None and str(reply.err.encoding) != ENCODING


def liveliness_present(session: zenoh.Session, key: str, timeout_s: float) -> bool:
    """Whether a liveliness token on ``key`` is declared right now."""
    try:
        return any(r.ok is not None for r in session.liveliness().get(key, timeout=timeout_s))
    except zenoh.ZError:
        return False


class LivelinessWatch:
    """A liveliness subscriber that reports up/down transitions (see ``watch_liveliness``)."""

    def __init__(self, callback: Callable[[bool], None]) -> None:
        self._callback = callback
        self._lock = threading.Lock()
        self._state: bool | None = None
        self.subscriber: Any = None

    def report(self, up: bool) -> None:
        """Call the callback if ``up`` differs from the last state reported."""
        with self._lock:
            if self._state == up:
                return
            self._state = up
            try:
                self._callback(up)
            except Exception:  # a caller's bug must not kill the zenoh callback thread
                logger.exception("liveliness callback failed")

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: PUT = token declared, DELETE = gone."""
        self.report(sample.kind == zenoh.SampleKind.PUT)

    def undeclare(self) -> None:
        """Stop watching."""
        if self.subscriber is not None:
            self.subscriber.undeclare()
            self.subscriber = None


def watch_liveliness(
    session: zenoh.Session, key: str, callback: Callable[[bool], None], timeout_s: float = 1.0
) -> LivelinessWatch:
    """Call ``callback(True/False)`` now and whenever a liveliness token on ``key`` comes or goes.

    The state now comes from a liveliness query made *before* the subscriber is declared: one
    made just after a session's first liveliness subscriber is answered locally, before the
    router has sent the tokens it knows, and finds none (seen with eclipse-zenoh 1.10: every
    time on a fresh session). The subscriber asks for history too (tokens declared meanwhile
    arrive as PUT); repeats of the state are dropped.

    Raises:
        NgmUnavailable: The session refused the subscriber (closed).
    """
    watch = LivelinessWatch(callback)
    watch.report(liveliness_present(session, key, timeout_s))
    try:
        watch.subscriber = session.liveliness().declare_subscriber(
            key, watch.on_sample, history=True
        )
    except zenoh.ZError as exc:
        raise NgmUnavailable(f"{key}: cannot watch liveliness: {exc}") from None
    return watch


def decode_reply(data: bytes, model: type[Any], key: str) -> Any:
    """Decode a reply payload, turning a malformed one into ``NgmServerError``."""
    try:
        return decode(data, model)
    except SchemaError as exc:
        raise NgmServerError(f"{key}: malformed reply ({exc})") from None
