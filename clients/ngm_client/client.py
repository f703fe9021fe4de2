"""``NgmClient``: what SLAM front-ends and planners import to talk to an NGM service.

The ingest calls (``add_keyframe``, ``update_graph``, ``send_frame_pose``) and their retry path
live in ``ngm_client._ingest``, readiness (``wait_until_ready``, ``wait_until_warm``) in
``ngm_client._ready``, the subscriptions (``subscribe_events``, ``watch_service``) in
``ngm_client._watch``; this module holds the connection, status, queries and admin.

Example:
    >>> from ngm_client import NgmClient
    >>> with NgmClient.connect("tcp/127.0.0.1:7447") as ngm:           # doctest: +SKIP
    ...     ngm.wait_until_ready(timeout_s=30)
    ...     ngm.add_keyframe(0, rgb, depth_m, intrinsics, T_W_C)
    ...     res = ngm.sdf(points_W)          # res.sdf_m, res.observed
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import zenoh

from ngm_client import _transport as zt
from ngm_client._identity import ServiceIdentity
from ngm_client._ingest import IngestCalls, RetryPolicy, check_writer_id, default_writer_id
from ngm_client._ready import ReadinessCalls
from ngm_client._watch import WatchCalls
from ngm_client.errors import NgmInvalidRequest
from ngm_client.results import Mesh, RenderedView, SdfQueryResult, as_intrinsics, build_message
from ngm_schemas import (
    Ack,
    AdminRequest,
    MapKeys,
    MeshReply,
    MeshRequest,
    RenderReply,
    RenderRequest,
    SdfReply,
    SdfRequest,
    StatusReply,
    StatusRequest,
    encode,
)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class NgmClient(IngestCalls, ReadinessCalls, WatchCalls):
    """A connection to one map of an NGM service. Thread-safe; share one per process.

    Args:
        session: An open Zenoh session (see ``connect`` to open one).
        map_id: Map to talk to (keys ``ngm/<map_id>/...``).
        timeout_s: Default timeout of every request but mesh and render.
        slow_timeout_s: Default timeout of mesh and render requests: the service's own
            deadline for them (``engine.slow_query_timeout_s``, 300 s), so that a big map's
            mesh is not given up by the client while the service still works on it.
        ingest_retry_s: How long an ingest call is resent on BUSY / unavailable / timeout /
            not ready (no new attempt starts later than this after the first); then the last
            error is raised. Long enough for a service or router restart, or a short partition.
        ingest_retries: Also stop after this many attempts (1: never resend); None: only
            ``ingest_retry_s`` bounds the retries.
        backoff_s: First retry delay; doubles per attempt, at most 1 s.
        writer_id: Who this client writes the map as (one writer per map, docs/client.md
            "One writer per map"); default ``<host>-<pid>``: every client of one process is
            the same writer. Give a front-end a stable id to keep its lease across restarts.
        service_id: The Zenoh session id of the service to accept replies from; default:
            discovered from its token ``ngm/<m>/svc/<id>`` (again after it restarted). A reply
            of any other session is refused (docs/client.md "Only the service answers").
        owns_session: Close the session in ``close``.
    """

    def __init__(
        self,
        session: zenoh.Session,
        map_id: str = "default",
        *,
        timeout_s: float = 10.0,
        slow_timeout_s: float = 300.0,
        ingest_retry_s: float = 30.0,
        ingest_retries: int | None = None,
        backoff_s: float = 0.05,
        writer_id: str | None = None,
        service_id: str | None = None,
        owns_session: bool = False,
    ) -> None:
        self.session = session
        self.keys = MapKeys(map_id)
        self.timeout_s = timeout_s
        self.slow_timeout_s = slow_timeout_s
        attempts = None if ingest_retries is None else max(1, ingest_retries)
        self.retry = RetryPolicy(budget_s=ingest_retry_s, attempts=attempts, backoff_s=backoff_s)
        self.writer_id = default_writer_id() if writer_id is None else check_writer_id(writer_id)
        self._writer_token: Any = None
        self.identity = ServiceIdentity(session, self.keys, service_id)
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
            **kwargs: ``timeout_s``, ``slow_timeout_s``, ``ingest_retry_s``, ``ingest_retries``,
                ``backoff_s``, ``writer_id``, ``service_id`` (see the class).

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
        """Withdraw the writer token; close the session if this client opened it."""
        self._release_writer_token()
        if self._owns_session:
            self.session.close()

    def __enter__(self) -> NgmClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- readiness and status -------------------------------------------------------------

    def status(self, timeout_s: float | None = None) -> StatusReply:
        """The service's status (keyframes, fields, iterations, device, queues, map version).

        Example:
            >>> ngm.status().keyframes   # doctest: +SKIP
            42
        """
        data = self._request(self.keys.status, StatusRequest(), timeout_s, zt.PRIORITY_INGEST)
        return zt.decode_reply(data, StatusReply, self.keys.status)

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
        req = build_message(SdfRequest, points=pts, with_grad=with_grad, with_color=with_color)
        data = self._request(self.keys.sdf, req, timeout_s, zt.PRIORITY_QUERY)
        return SdfQueryResult.from_reply(zt.decode_reply(data, SdfReply, self.keys.sdf))

    def mesh(
        self,
        voxel_size_m: float = 0.02,
        bounds: Any = None,
        format: str = "ply",
        *,
        since_version: int | None = None,
        timeout_s: float | None = None,
    ) -> Mesh:
        """Extract a mesh of the map.

        Args:
            voxel_size_m: Marching-cubes voxel size, metres.
            bounds: None (the whole map) or ``(min_xyz, max_xyz)`` in world metres.
            format: ``ply`` or ``glb`` (file bytes in ``Mesh.data``) or ``arrays``.
            since_version: Only the blocks that changed after this map version (pass the last
                reply's ``map_version``): ``Mesh.region_blocks`` lists them, and their
                triangles replace what you had there (``Mesh.face_blocks``); None in it means
                the service sent a whole mesh.
            timeout_s: Request timeout (default ``slow_timeout_s``).

        Returns:
            ``Mesh``; ``Mesh.save(path)`` writes the PLY/GLB file.

        Example:
            >>> full = ngm.mesh(0.02, format="arrays")                        # doctest: +SKIP
            >>> news = ngm.mesh(0.02, format="arrays", since_version=full.map_version)  # +SKIP
        """
        lo, hi = (None, None) if bounds is None else (list(bounds[0]), list(bounds[1]))
        req = build_message(
            MeshRequest, voxel_size_m=voxel_size_m, bounds_min=lo, bounds_max=hi, format=format,
            since_version=since_version,
        )  # type: ignore[arg-type]  # fmt: skip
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
        req = build_message(
            RenderRequest,
            T_W_C=np.asarray(T_W_C),
            intrinsics=as_intrinsics(intrinsics, width, height),
            outputs=list(outputs),
        )  # type: ignore[arg-type]
        timeout_s = self.slow_timeout_s if timeout_s is None else timeout_s
        data = self._request(self.keys.render, req, timeout_s, zt.PRIORITY_BULK)
        return RenderedView.from_reply(zt.decode_reply(data, RenderReply, self.keys.render))

    # ---- admin -----------------------------------------------------------------------

    def save(self, timeout_s: float | None = None) -> Ack:
        """Ask the service to write a checkpoint to its data dir (``Ack.detail``: its file name)."""
        data = self._request(self.keys.save, AdminRequest(), timeout_s, zt.PRIORITY_BULK)
        return zt.decode_reply(data, Ack, self.keys.save)

    def reset(self, timeout_s: float | None = None) -> Ack:
        """Ask the service to forget every keyframe and field."""
        data = self._request(self.keys.reset, AdminRequest(), timeout_s, zt.PRIORITY_INGEST)
        return zt.decode_reply(data, Ack, self.keys.reset)

    # ---- plumbing -------------------------------------------------------------------------

    def _request(self, key: str, req: Any, timeout_s: float | None, priority: Any) -> bytes:
        timeout = self.timeout_s if timeout_s is None else timeout_s
        return zt.request(
            self.session,
            key,
            encode(req),
            timeout_s=timeout,
            priority=priority,
            identity=self.identity,
        )
