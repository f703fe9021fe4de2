"""``NgmClient``: what SLAM front-ends and planners import to talk to an NGM service.

(Over 300 lines on purpose: one method per endpoint, each with its documented example.)

Example:
    >>> from ngm_client import NgmClient
    >>> with NgmClient.connect("tcp/127.0.0.1:7447") as ngm:           # doctest: +SKIP
    ...     ngm.wait_until_ready(timeout_s=30)
    ...     ngm.add_keyframe(0, rgb, depth_m, intrinsics, T_W_C)
    ...     res = ngm.sdf(points_W)          # res.sdf_m, res.observed
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, TypeVar

import numpy as np
import zenoh

from ngm_client import _transport as zt
from ngm_client.errors import (
    NgmBusy,
    NgmError,
    NgmInvalidRequest,
    NgmNotReady,
    NgmTimeout,
    NgmUnavailable,
)
from ngm_client.results import Mesh, RenderedView, SdfQueryResult, as_intrinsics
from ngm_schemas import (
    ENCODING,
    Ack,
    AdminRequest,
    FrameMsg,
    GraphUpdateMsg,
    KeyframeMsg,
    MapEvent,
    MapKeys,
    MeshReply,
    MeshRequest,
    RenderReply,
    RenderRequest,
    SdfReply,
    SdfRequest,
    StatusReply,
    StatusRequest,
    decode,
    encode,
    schema_error_from,
)

logger = logging.getLogger(__name__)

M = TypeVar("M")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
_RETRYABLE = (NgmBusy, NgmUnavailable, NgmTimeout, NgmNotReady)


class NgmClient:
    """A connection to one map of an NGM service. Thread-safe; share one per process.

    Args:
        session: An open Zenoh session (see ``connect`` to open one).
        map_id: Map to talk to (keys ``ngm/<map_id>/...``).
        timeout_s: Default timeout of every request but mesh and render.
        slow_timeout_s: Default timeout of mesh and render requests: the service's own
            deadline for them (``engine.slow_query_timeout_s``, 300 s), so that a big map's
            mesh is not given up by the client while the service still works on it.
        ingest_retries: Attempts of an ingest call on BUSY / unavailable / timeout / not ready.
        backoff_s: First retry delay; doubles per attempt, at most 2 s.
        owns_session: Close the session in ``close``.
    """

    def __init__(
        self,
        session: zenoh.Session,
        map_id: str = "default",
        *,
        timeout_s: float = 10.0,
        slow_timeout_s: float = 300.0,
        ingest_retries: int = 8,
        backoff_s: float = 0.05,
        owns_session: bool = False,
    ) -> None:
        self.session = session
        self.keys = MapKeys(map_id)
        self.timeout_s = timeout_s
        self.slow_timeout_s = slow_timeout_s
        self.ingest_retries = max(1, ingest_retries)
        self.backoff_s = backoff_s
        self._owns_session = owns_session

    @classmethod
    def connect(
        cls,
        endpoint: str | Sequence[str] | zenoh.Session = DEFAULT_ENDPOINT,
        map_id: str = "default",
        *,
        connect_timeout_s: float = 10.0,
        user: str | None = None,
        password: str | None = None,
        root_ca_certificate: str | None = None,
        connect_certificate: str | None = None,
        connect_private_key: str | None = None,
        **kwargs: Any,
    ) -> NgmClient:
        """Connect to a Zenoh router (waiting for it) or wrap an existing session.

        Args:
            endpoint: Router endpoint(s) such as ``"tcp/127.0.0.1:7447"`` (``"tls/host:port"``
                for TLS), or a session.
            map_id: Map to talk to.
            connect_timeout_s: How long to wait for the router to accept the connection.
            user: Zenoh user/password authentication: the user (with ``password``).
            password: Its password.
            root_ca_certificate: PEM file of the CA of the router's TLS certificate.
            connect_certificate: PEM client certificate for mutual TLS.
            connect_private_key: Its PEM private key.
            **kwargs: ``timeout_s``, ``slow_timeout_s``, ``ingest_retries``, ``backoff_s`` (see
                the class).

        Returns:
            The client; close it (or use it as a context manager) when done.

        Raises:
            NgmUnavailable: No router accepted the connection in time (also: credentials or
                TLS certificate refused).
            NgmInvalidRequest: Inconsistent credentials (user without password, ...).

        Example:
            >>> ngm = NgmClient.connect("tcp/127.0.0.1:7447", map_id="lab")  # doctest: +SKIP
        """
        if isinstance(endpoint, zenoh.Session):
            return cls(endpoint, map_id, **kwargs)
        endpoints = [endpoint] if isinstance(endpoint, str) else list(endpoint)
        try:
            security = zt.security_settings(
                user=user,
                password=password,
                root_ca_certificate=root_ca_certificate,
                connect_certificate=connect_certificate,
                connect_private_key=connect_private_key,
            )
        except ValueError as exc:
            raise NgmInvalidRequest(str(exc)) from None
        session = zt.open_session(endpoints, connect_timeout_s, security)
        return cls(session, map_id, owns_session=True, **kwargs)

    def close(self) -> None:
        """Close the session if this client opened it."""
        if self._owns_session:
            self.session.close()

    def __enter__(self) -> NgmClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- readiness and status -------------------------------------------------------------

    def wait_until_ready(self, timeout_s: float = 30.0, poll_s: float = 0.1) -> StatusReply:
        """Block until the service's liveliness token is up and it answers status as ready.

        Args:
            timeout_s: Longest wait.
            poll_s: Delay between two attempts.

        Returns:
            The first ready status.

        Raises:
            NgmUnavailable: The service did not become ready in time.

        Example:
            >>> status = ngm.wait_until_ready(timeout_s=60)   # doctest: +SKIP
            >>> status.device
            'cpu'
        """
        deadline = time.monotonic() + timeout_s
        last = "no liveliness token"
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise NgmUnavailable(
                    f"{self.keys.prefix}: not ready after {timeout_s:.3g} s ({last})"
                )
            if zt.liveliness_present(self.session, self.keys.alive, min(1.0, remaining)):
                try:
                    status = self.status(timeout_s=max(0.1, min(5.0, remaining)))
                    if status.ready:
                        return status
                    last = "service not ready"
                except NgmError as exc:
                    last = str(exc)
            time.sleep(min(poll_s, max(0.0, deadline - time.monotonic())))

    def status(self, timeout_s: float | None = None) -> StatusReply:
        """The service's status (keyframes, fields, iterations, device, queues, map version).

        Example:
            >>> ngm.status().keyframes   # doctest: +SKIP
            42
        """
        data = self._request(self.keys.status, StatusRequest(), timeout_s, zt.PRIORITY_INGEST)
        return zt.decode_reply(data, StatusReply, self.keys.status)

    # ---- ingest ---------------------------------------------------------------------------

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

        Resent with back-off on BUSY, timeouts and unavailability; the service deduplicates by
        ``keyframe_id`` (``Ack.duplicate`` is then true).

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
        msg = _build(
            KeyframeMsg,
            keyframe_id=keyframe_id,
            timestamp_s=timestamp_s,
            T_W_C=np.asarray(T_W_C),
            intrinsics=as_intrinsics(intrinsics),
            rgb=np.ascontiguousarray(rgb),
            depth=np.ascontiguousarray(depth),
            depth_scale=depth_scale,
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
        msg = _build(
            GraphUpdateMsg,
            seq=seq,
            poses=[{"keyframe_id": k, "T_W_C": np.asarray(T)} for k, T in poses_W_C.items()],
            removed=list(removed),
            edges=[{"from_id": a, "to_id": b, "kind": kind} for a, b, kind in edges],
        )
        return self._ingest(self.keys.graph, msg, timeout_s)

    def send_frame_pose(
        self, T_W_C: np.ndarray, *, frame_index: int = 0, timestamp_s: float = 0.0
    ) -> None:
        """Publish the tracking pose of the current frame (best effort, not acknowledged).

        Example:
            >>> ngm.send_frame_pose(T_W_C, frame_index=120)   # doctest: +SKIP
        """
        msg = _build(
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

    # ---- queries --------------------------------------------------------------------------

    def sdf(
        self,
        points_W: np.ndarray,
        *,
        with_grad: bool = False,
        with_color: bool = False,
        timeout_s: float | None = None,
    ) -> SdfQueryResult:
        """Signed distance at world points (with gradient and colour when asked).

        Args:
            points_W: ``[N, 3]`` world points, metres (cast to float32).
            with_grad: Also return the SDF gradient ``[N, 3]``.
            with_color: Also return the colour ``[N, 3]`` uint8.
            timeout_s: Request timeout.

        Returns:
            ``SdfQueryResult`` with ``sdf_m``, ``observed`` (False = unobserved, treat as
            unknown), ``grad``, ``color``, ``map_version``.

        Example:
            >>> res = ngm.sdf(np.array([[0.0, 0.0, 1.0]]))   # doctest: +SKIP
            >>> res.sdf_m.shape, res.observed.dtype
            ((1,), dtype('bool'))
        """
        arr = np.asarray(points_W, dtype=np.float32)
        if arr.shape[-1:] != (3,) or arr.ndim > 2:
            raise NgmInvalidRequest(
                f"invalid request: points_W: expected [N, 3] points, got shape {list(arr.shape)}"
            )
        pts = np.ascontiguousarray(arr.reshape(-1, 3))
        req = _build(SdfRequest, points=pts, with_grad=with_grad, with_color=with_color)
        data = self._request(self.keys.sdf, req, timeout_s, zt.PRIORITY_QUERY)
        return SdfQueryResult.from_reply(zt.decode_reply(data, SdfReply, self.keys.sdf))

    def mesh(
        self,
        voxel_size_m: float = 0.02,
        bounds: Any = None,
        format: str = "ply",
        *,
        timeout_s: float | None = None,
    ) -> Mesh:
        """Extract a mesh of the map.

        Args:
            voxel_size_m: Marching-cubes voxel size, metres.
            bounds: None (the whole map) or ``(min_xyz, max_xyz)`` in world metres.
            format: ``ply`` or ``glb`` (file bytes in ``Mesh.data``) or ``arrays``.
            timeout_s: Request timeout (default ``slow_timeout_s``).

        Returns:
            ``Mesh``; ``Mesh.save(path)`` writes the PLY/GLB file.

        Example:
            >>> ngm.mesh(0.02).save("map.ply")   # doctest: +SKIP
        """
        lo, hi = (None, None) if bounds is None else (list(bounds[0]), list(bounds[1]))
        req = _build(
            MeshRequest, voxel_size_m=voxel_size_m, bounds_min=lo, bounds_max=hi, format=format
        )  # type: ignore[arg-type]
        timeout_s = self.slow_timeout_s if timeout_s is None else timeout_s
        data = self._request(self.keys.mesh, req, timeout_s, zt.PRIORITY_BULK)
        return Mesh.from_reply(zt.decode_reply(data, MeshReply, self.keys.mesh))

    def render(
        self,
        T_W_C: np.ndarray,
        intrinsics: Any,
        width: int | None = None,
        height: int | None = None,
        *,
        outputs: Sequence[str] = ("rgb", "depth"),
        timeout_s: float | None = None,
    ) -> RenderedView:
        """Render the map from a camera.

        Args:
            T_W_C: 4x4 camera-to-world pose.
            intrinsics: Camera (as for ``add_keyframe``).
            width: Image width; the intrinsics are rescaled when it differs from theirs.
            height: Image height (same rule).
            outputs: Any of ``rgb``, ``depth``, ``normals``.
            timeout_s: Request timeout (default ``slow_timeout_s``).

        Returns:
            ``RenderedView`` with ``rgb`` uint8 ``[H, W, 3]`` and ``depth_m`` float32 ``[H, W]``.

        Example:
            >>> view = ngm.render(T_W_C, K, 320, 240)   # doctest: +SKIP
        """
        req = _build(
            RenderRequest,
            T_W_C=np.asarray(T_W_C),
            intrinsics=as_intrinsics(intrinsics, width, height),
            outputs=list(outputs),
        )  # type: ignore[arg-type]
        timeout_s = self.slow_timeout_s if timeout_s is None else timeout_s
        data = self._request(self.keys.render, req, timeout_s, zt.PRIORITY_BULK)
        return RenderedView.from_reply(zt.decode_reply(data, RenderReply, self.keys.render))

    # ---- admin and events -----------------------------------------------------------------

    def save(self, timeout_s: float | None = None) -> Ack:
        """Ask the service to write a checkpoint to its data dir (``Ack.detail`` = path)."""
        data = self._request(self.keys.save, AdminRequest(), timeout_s, zt.PRIORITY_BULK)
        return zt.decode_reply(data, Ack, self.keys.save)

    def reset(self, timeout_s: float | None = None) -> Ack:
        """Ask the service to forget every keyframe and field."""
        data = self._request(self.keys.reset, AdminRequest(), timeout_s, zt.PRIORITY_INGEST)
        return zt.decode_reply(data, Ack, self.keys.reset)

    def subscribe_events(self, callback: Callable[[MapEvent], None]) -> Any:
        """Call ``callback(MapEvent)`` for every map change; undeclare the returned subscriber.

        Example:
            >>> sub = ngm.subscribe_events(lambda ev: print(ev.map_version))  # doctest: +SKIP
        """

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(decode(sample.payload.to_bytes(), MapEvent))
            except Exception:  # a viewer's bug must not kill the zenoh callback thread
                logger.exception("map event callback failed")

        return self.session.declare_subscriber(self.keys.events, on_sample)

    # ---- plumbing -------------------------------------------------------------------------

    def _request(self, key: str, req: Any, timeout_s: float | None, priority: Any) -> bytes:
        timeout = self.timeout_s if timeout_s is None else timeout_s
        return zt.request(self.session, key, encode(req), timeout_s=timeout, priority=priority)

    def _ingest(self, key: str, msg: Any, timeout_s: float | None) -> Ack:
        payload = encode(msg)
        timeout = self.timeout_s if timeout_s is None else timeout_s
        delay = self.backoff_s
        for attempt in range(1, self.ingest_retries + 1):
            try:
                data = zt.request(
                    self.session, key, payload, timeout_s=timeout, priority=zt.PRIORITY_INGEST
                )
                return zt.decode_reply(data, Ack, key)
            except _RETRYABLE as exc:
                if attempt == self.ingest_retries:
                    raise
                logger.debug("%s attempt %d failed (%s); retry in %.2f s", key, attempt, exc, delay)
                time.sleep(delay)
                delay = min(2.0, delay * 2)
        raise AssertionError("unreachable")  # pragma: no cover


def _build(model: Callable[..., M], **fields: Any) -> M:
    """Build a wire message; invalid arguments raise ``NgmInvalidRequest`` naming the field."""
    try:
        return model(**fields)
    except ValueError as exc:  # pydantic's ValidationError is a ValueError
        message = schema_error_from(exc).message if hasattr(exc, "errors") else str(exc)
        raise NgmInvalidRequest(f"invalid request: {message}") from None
