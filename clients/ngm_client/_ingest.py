"""Acknowledged ingest: ``NgmClient``'s keyframe, graph-update and frame-pose calls and their
retry path.

An ingest call is resent with the *same* encoded payload (same keyframe id, same graph ``seq``)
until the service acknowledges it, a non-retryable error comes back, or the retry budget is
spent. The service deduplicates by id and ``seq`` (also across its restarts: it replays its
write-ahead log), so a resend of something it already stored is answered with
``Ack.duplicate = True`` and is never stored twice. The budget is time, not only a count: a
service restart (import, recovery) or a network partition takes seconds, and the caller must be
told (the last error is raised) when it did not end in time.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import socket
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from ngm_client import _transport as zt
from ngm_client._identity import ServiceIdentity
from ngm_client.errors import (
    NgmBusy,
    NgmInvalidRequest,
    NgmNotReady,
    NgmTimeout,
    NgmUnavailable,
)
from ngm_client.results import as_intrinsics, build_message
from ngm_schemas import (
    ENCODING,
    WRITER_ID_PATTERN,
    Ack,
    FrameMsg,
    GraphUpdateMsg,
    KeyframeMsg,
    MapKeys,
    encode,
)

logger = logging.getLogger(__name__)

RETRYABLE = (NgmBusy, NgmUnavailable, NgmTimeout, NgmNotReady)
"""Errors after which an ingest call is resent (the service may be restarting, or busy)."""


def default_writer_id() -> str:
    """``<host>-<pid>``, reduced to the characters a writer id may hold (at most 64)."""
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


def check_writer_id(writer_id: str) -> str:
    """``writer_id`` if it matches ``ngm_schemas.WRITER_ID_PATTERN``.

    Raises:
        NgmInvalidRequest: It does not (names the pattern).
    """
    if not isinstance(writer_id, str) or re.fullmatch(WRITER_ID_PATTERN, writer_id) is None:
        raise NgmInvalidRequest(
            f"invalid request: writer_id: {writer_id!r} does not match {WRITER_ID_PATTERN}"
        )
    return writer_id


@dataclass(frozen=True)
class RetryPolicy:
    """When an ingest call is resent, and when it gives up.

    Attributes:
        budget_s: No new attempt starts later than this after the first one (each attempt
            may still take up to its own timeout).
        attempts: Most attempts in all (1: never resend); None: bounded by ``budget_s`` only.
        backoff_s: Delay before the first resend; it doubles per attempt up to
            ``max_backoff_s`` (and never goes past the budget).
        max_backoff_s: Longest delay between two attempts.
    """

    budget_s: float = 30.0
    attempts: int | None = None
    backoff_s: float = 0.05
    max_backoff_s: float = 1.0


def send_acked(
    session: zenoh.Session,
    key: str,
    payload: bytes,
    *,
    timeout_s: float,
    policy: RetryPolicy,
    identity: ServiceIdentity | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> Ack:
    """Send one encoded ingest message until it is acknowledged.

    Args:
        session: Open session.
        key: The ingest key (``ngm/<m>/keyframe`` or ``ngm/<m>/graph``).
        payload: The encoded message; every attempt sends exactly these bytes.
        timeout_s: Timeout of each attempt.
        policy: Retry budget and back-off.
        identity: Accept only replies of this service's session.
        clock: Monotonic clock (tests).
        sleep: Sleep function (tests).

    Returns:
        The service's ``Ack`` (``duplicate`` when an earlier attempt, or an earlier call, had
        already stored it).

    Raises:
        NgmError: A non-retryable error at once, or the last retryable one when the budget
            or the attempts are spent; its ``details`` then hold ``attempts`` and
            ``retried_s`` (seconds since the first attempt).
    """
    start = clock()
    delay = policy.backoff_s
    attempt = 0
    while True:
        attempt += 1
        try:
            data = zt.request(
                session,
                key,
                payload,
                timeout_s=timeout_s,
                priority=zt.PRIORITY_INGEST,
                identity=identity,
            )
            ack: Ack = zt.decode_reply(data, Ack, key)
        except RETRYABLE as exc:
            elapsed = clock() - start
            remaining = policy.budget_s - elapsed
            if remaining <= 0 or (policy.attempts is not None and attempt >= policy.attempts):
                exc.details.update(attempts=attempt, retried_s=round(elapsed, 3))
                logger.info(
                    "%s: gave up after %d attempts in %.1f s: %s", key, attempt, elapsed, exc
                )
                raise
            wait = min(delay, remaining)
            logger.debug("%s attempt %d failed (%s); retry in %.2f s", key, attempt, exc, wait)
            sleep(wait)
            delay = min(policy.max_backoff_s, delay * 2)
        else:
            if attempt > 1:
                logger.info(
                    "%s: acknowledged at attempt %d (%.1f s)", key, attempt, clock() - start
                )
            return ack


class IngestCalls:
    """The ingest half of ``NgmClient`` (it provides ``session``, ``keys``, ``timeout_s`` and
    ``retry``)."""

    session: zenoh.Session
    keys: MapKeys
    timeout_s: float
    retry: RetryPolicy
    writer_id: str
    identity: ServiceIdentity
    _writer_token: Any

    def add_keyframe(
        self,
        keyframe_id: int,
        rgb: np.ndarray,
        depth: np.ndarray,
        intrinsics: Any,
        T_W_C: np.ndarray,
        *,
        timestamp_s: float = 0.0,
        depth_scale: float | None = None,
        timeout_s: float | None = None,
    ) -> Ack:
        """Send a posed RGB-D keyframe; returns once the service has stored it.

        Resent unchanged with back-off on BUSY, timeouts, not-ready and unavailability (a
        service restart, a router restart, a broken link) for up to ``ingest_retry_s``; the
        service deduplicates by ``keyframe_id`` (``Ack.duplicate`` is then true). When that
        budget is spent the last error is raised: the keyframe may or may not be stored, and
        sending it again later is safe.

        Args:
            keyframe_id: Front-end id, unique per map.
            rgb: uint8 ``[H, W, 3]``.
            depth: float32 metres ``[H, W]`` (0 = missing), or uint16 with ``depth_scale``.
            intrinsics: ``IntrinsicsMsg``, a dict or any object with fx, fy, cx, cy, width,
                height.
            T_W_C: 4x4 camera-to-world pose (OpenCV camera); its rotation must be orthonormal
                within ``ngm_schemas.ROTATION_TOL`` (1e-2), the service re-orthonormalises it.
            timestamp_s: Capture time.
            depth_scale: Units per metre of uint16 depth (e.g. 1000).
            timeout_s: Timeout of each attempt.

        Returns:
            The service's ``Ack``.

        Example:
            >>> ack = ngm.add_keyframe(7, rgb, depth_m, K, T_W_C)   # doctest: +SKIP
            >>> ack.id, ack.duplicate
            (7, False)
        """
        msg = build_message(
            KeyframeMsg,
            keyframe_id=keyframe_id,
            timestamp_s=timestamp_s,
            T_W_C=np.asarray(T_W_C),
            intrinsics=as_intrinsics(intrinsics),
            rgb=np.ascontiguousarray(rgb),
            depth=np.ascontiguousarray(depth),
            depth_scale=depth_scale,
            writer_id=self.writer_id,
        )
        return self._ingest(self.keys.keyframe, msg, timeout_s)

    def update_graph(
        self,
        seq: int,
        poses_W_C: Mapping[int, np.ndarray],
        *,
        removed: Iterable[int] = (),
        edges: Iterable[tuple[int, int, str]] = (),
        timeout_s: float | None = None,
    ) -> Ack:
        """Send a pose-graph update (e.g. after a loop closure); fields move with keyframes.

        Retried like ``add_keyframe``; the service deduplicates by ``seq``.

        Args:
            seq: Monotonic update number (dedupe key).
            poses_W_C: keyframe id -> new 4x4 camera-to-world pose (rotation orthonormal within
                ``ngm_schemas.ROTATION_TOL``, re-orthonormalised by the service).
            removed: Keyframe ids dropped from the graph.
            edges: ``(from_id, to_id, kind)`` with kind odometry, loop or covisibility.
            timeout_s: Timeout of each attempt.

        Returns:
            The service's ``Ack``.

        Example:
            >>> ngm.update_graph(1, {0: T0, 1: T1})   # doctest: +SKIP
        """
        msg = build_message(
            GraphUpdateMsg,
            seq=seq,
            poses=[{"keyframe_id": k, "T_W_C": np.asarray(T)} for k, T in poses_W_C.items()],
            removed=list(removed),
            edges=[{"from_id": a, "to_id": b, "kind": kind} for a, b, kind in edges],
            writer_id=self.writer_id,
        )
        return self._ingest(self.keys.graph, msg, timeout_s)

    def send_frame_pose(
        self, T_W_C: np.ndarray, *, frame_index: int = 0, timestamp_s: float = 0.0
    ) -> None:
        """Publish the tracking pose of the current frame (best effort, not acknowledged).

        Example:
            >>> ngm.send_frame_pose(T_W_C, frame_index=120)   # doctest: +SKIP
        """
        msg = build_message(
            FrameMsg, frame_index=frame_index, timestamp_s=timestamp_s, T_W_C=np.asarray(T_W_C)
        )
        try:
            self.session.put(
                self.keys.frame,
                encode(msg),
                encoding=ENCODING,
                priority=zt.PRIORITY_INGEST,
                congestion_control=zenoh.CongestionControl.DROP,
            )
        except zenoh.ZError as exc:
            raise NgmUnavailable(f"{self.keys.frame}: {exc}") from None

    def _ingest(self, key: str, msg: Any, timeout_s: float | None) -> Ack:
        self._declare_writer_token()
        timeout = self.timeout_s if timeout_s is None else timeout_s
        return send_acked(
            self.session,
            key,
            encode(msg),
            timeout_s=timeout,
            policy=self.retry,
            identity=self.identity,
        )

    def _declare_writer_token(self) -> None:
        """Before the first write: the liveliness token that holds this writer's lease on
        the map while the session lives (the service watches ``ngm/<m>/writer/*``)."""
        if self._writer_token is not None:
            return
        try:
            self._writer_token = self.session.liveliness().declare_token(
                self.keys.writer(self.writer_id)
            )
        except zenoh.ZError as exc:  # the lease then lasts only writer_lease_s per write
            logger.warning("writer token not declared: %s", exc)

    def _release_writer_token(self) -> None:
        token, self._writer_token = self._writer_token, None
        if token is not None:
            with contextlib.suppress(zenoh.ZError):  # a closed session took the token along
                token.undeclare()
