"""Composition root: settings -> device -> mapper -> engine -> Zenoh session -> server.

``start_service`` builds a running service (used by ``serve``, ``ngm_service.demo``, benchmarks
and tests); ``serve`` runs one until SIGINT/SIGTERM; ``status`` prints a running service's status
as JSON. Nothing here imports ``ngm_service.demo``: the demo uses this module, not the reverse.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ngm_service.config import NgmSettings
from ngm_service.process_setup import setup_logging, tune_allocator, use_kernel_cache

logger = logging.getLogger(__name__)

SLOW_STOP_S = 5.0
"""A shutdown longer than this logs where its time went."""


@dataclass
class RunningService:
    """A started service: engine, Zenoh server and the session they use.

    Attributes:
        settings: Effective settings.
        engine: The running engine.
        server: The Zenoh server.
        session: The Zenoh session (the embedded router, or a client of one).
        locators: Where clients connect (the router's bound endpoints).
        owns_session: Close the session in ``close``.
    """

    settings: NgmSettings
    engine: Any
    server: Any
    session: Any
    locators: list[str]
    owns_session: bool = True

    @property
    def endpoint(self) -> str:
        """The first endpoint clients can connect to."""
        return self.locators[0]

    def close(self) -> None:
        """Stop accepting, finish in-flight work, checkpoint (with a data dir), close."""
        t0 = time.monotonic()
        self.server.close()
        t1 = time.monotonic()
        self.engine.stop()
        t2 = time.monotonic()
        if self.owns_session:
            self.session.close()
        t3 = time.monotonic()
        if t3 - t0 > SLOW_STOP_S:  # where a slow stop went (a supervisor kills at its limit)
            logger.warning(
                "shutdown took %.1f s: transport %.1f s, engine %.1f s, session %.1f s",
                t3 - t0, t1 - t0, t2 - t1, t3 - t2,
            )  # fmt: skip


def _build_mapper(settings: NgmSettings, device: Any) -> Any:
    from ngm_service.engine.mapper import Mapper

    return Mapper.from_settings(settings, device, kernels_in_background=True)


def warm_up_key(settings: NgmSettings, device: Any) -> str:
    """Key of the warm-up record (``core.compile_cache``): profile, device, a hash of the
    settings the compiled kernels depend on (map, training, queries, threads), and whether
    the kernel caches held anything at the start (``warm``) or not (``cold``)."""
    from ngm_service.core.compile_cache import kernels_cached
    from ngm_service.storage.checkpoint import config_hash

    parts = settings.model_dump(mode="json", include={"map", "training", "queries"})
    parts["torch_threads"] = settings.torch_threads
    state = "warm" if kernels_cached(settings.cache_dir) else "cold"
    return f"{settings.profile}/{device}/{config_hash(parts)[:12]}/{state}"


def _follow_warm_up(engine: Any, settings: NgmSettings, key: str) -> None:
    """Give the engine's warm-up the last recorded duration of ``key``, and record this one."""
    from ngm_service.core.compile_cache import cache_root, last_warm_up_s, record_warm_up

    root = cache_root(settings.cache_dir)
    engine.warm_up.expected_s = last_warm_up_s(root, key)
    engine.warm_up.on_done = lambda seconds: record_warm_up(root, key, seconds)


def start_service(settings: NgmSettings, *, session: Any = None) -> RunningService:
    """Build and start the service described by ``settings``.

    Args:
        settings: Effective settings (transport mode router: an embedded router listening on
            ``transport.listen``; client: joins ``transport.connect``).
        session: Use this open Zenoh session instead of opening one (not closed by ``close``).

    Returns:
        The running service.

    Raises:
        InsecureListenError: An embedded router would listen beyond loopback without
            authentication and ``transport.auth.insecure`` is not set (nothing was started).
    """
    from ngm_service import __version__
    from ngm_service.transport.handlers import ServiceInfo
    from ngm_service.transport.security import refuse_unauthenticated
    from ngm_service.transport.server import NgmServer
    from ngm_service.transport.session import bound_locators, open_service_session

    tc = settings.transport
    if session is None and tc.mode == "router":  # before the engine recovers a large log
        refuse_unauthenticated(tc.listen, tc.auth, tc.tls)
    owns = session is None
    # The router first: clients connect while torch loads and the log replays (they wait
    # for the liveliness token, declared once everything below is up)
    session = open_service_session(tc) if owns else session
    try:
        engine = _start_engine(settings)
    except BaseException:
        if owns:
            session.close()
        raise
    locators = (bound_locators(session) if tc.mode == "router" else []) or list(
        tc.listen if tc.mode == "router" else tc.connect
    )
    eng = settings.engine
    info = ServiceInfo(
        map_id=tc.map_id,
        profile=settings.profile,
        service_version=__version__,
        max_query_points=tc.max_query_points,
        query_timeout_s=eng.query_timeout_s,
        ingest_timeout_s=tc.ingest_timeout_s,
        slow_timeout_s=eng.slow_query_timeout_s,
    )
    try:
        server = NgmServer(session, engine, tc, info)
        server.start()
    except BaseException:
        engine.stop()
        if owns:
            session.close()
        raise
    return RunningService(settings, engine, server, session, locators, owns)


def _start_engine(settings: NgmSettings) -> Any:
    """Device, mapper and engine of ``settings``, its log replayed, running."""
    import torch

    from ngm_service.core.device import choose_device
    from ngm_service.engine import MappingEngine
    from ngm_service.queries.mesh import mesh_to_bytes
    from ngm_service.storage.checkpoint import config_hash

    if settings.torch_threads:
        torch.set_num_threads(settings.torch_threads)
    device = choose_device(settings.device)
    key = warm_up_key(settings, device)  # before anything compiles: were the caches empty?
    engine = MappingEngine(
        _build_mapper(settings, device),
        settings.engine,
        iterations_per_frame=settings.training.iterations_per_frame,
        device=str(device),
        data_dir=settings.storage.data_dir,
        mesh_encoder=mesh_to_bytes,
        config_hash=config_hash(settings.model_dump(mode="json", exclude={"cache_dir"})),
        storage=settings.storage,
    )
    _follow_warm_up(engine, settings, key)
    engine.recover()
    engine.start()
    return engine


def apply_serve_args(args: argparse.Namespace, settings: NgmSettings) -> NgmSettings:
    """Fold the ``serve`` command-line options into the settings.

    Raises:
        SettingsError: The options make the transport settings invalid (secrets masked).
    """
    from pydantic import ValidationError

    from ngm_service.config import SettingsError, describe_validation_error

    transport: dict[str, Any] = {}
    if getattr(args, "map_id", None):
        transport["map_id"] = args.map_id
    if getattr(args, "connect", None):
        transport.update(mode="client", connect=list(args.connect))
    if getattr(args, "listen", None):
        transport["listen"] = list(args.listen)
    if getattr(args, "insecure", False):
        auth = settings.transport.auth
        transport["auth"] = {**(auth.model_dump() if auth else {}), "insecure": True}
    update: dict[str, Any] = {}
    if transport:
        try:
            update["transport"] = settings.transport.model_validate(
                {**settings.transport.model_dump(), **transport}
            )
        except ValidationError as exc:
            raise SettingsError(describe_validation_error(exc, ("transport",))) from None
    if getattr(args, "data_dir", None):
        update["storage"] = settings.storage.model_copy(update={"data_dir": Path(args.data_dir)})
    if getattr(args, "mode", None):
        update["engine"] = settings.engine.model_copy(update={"mode": args.mode})
    return settings.model_copy(update=update)


def _status_line(service: RunningService) -> str:
    from ngm_service.engine import GetStatus

    st = service.engine.call(GetStatus(), 5.0)
    m = st.map
    spilled = f" (in RAM {m.keyframes_in_ram}, spilled {m.keyframes_spilled})"
    return (
        f"keyframes={m.keyframes}{spilled if m.keyframes_spilled else ''} fields={m.fields} "
        f"iterations={m.iterations} it/s={st.iterations_per_s:.1f} queue={st.queues.total} "
        f"version={m.map_version}"
    )


def serve(args: argparse.Namespace, settings: NgmSettings) -> int:
    """Run the service until SIGINT/SIGTERM."""
    settings = apply_serve_args(args, settings)
    setup_logging(settings.log_level)
    tune_allocator()
    use_kernel_cache(settings)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    import zenoh

    from ngm_service.engine.device_fault import EXIT_DEVICE_FAULT
    from ngm_service.storage.data_dir import DataDirError, check_data_dir
    from ngm_service.transport.security import InsecureListenError

    if settings.storage.data_dir is not None:
        try:
            check_data_dir(settings.storage.data_dir)
        except DataDirError as exc:
            print(f"ngm-service serve: {exc}", file=sys.stderr)
            return 2
    try:
        service = start_service(settings)
    except InsecureListenError as exc:
        print(f"ngm-service serve: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, ValueError, zenoh.ZError) as exc:
        logger.error("cannot start: %s", exc)
        return 1
    logger.info(
        "ngm-service up: map %r, device %s, profile %s, endpoint %s",
        settings.transport.map_id,
        service.engine.device,
        settings.profile,
        service.endpoint,
    )
    faults = service.engine.faults
    faults.add_listener(lambda _: stop.set())  # a device fault: stop now, a supervisor restarts
    try:
        while not stop.wait(settings.engine.status_interval_s):
            try:
                logger.info("status: %s", _status_line(service))
            except Exception as exc:  # the log line must never stop the service
                logger.warning("status unavailable: %s", exc)
    finally:
        logger.info("shutting down")
        service.close()
    if faults.tripped:
        logger.critical("stopped after a device fault (exit %d)", EXIT_DEVICE_FAULT)
        return EXIT_DEVICE_FAULT
    logger.info("bye")
    return 0


def status(args: argparse.Namespace) -> int:
    """Print a running service's status as JSON."""
    from ngm_client import NgmClient, NgmError

    try:
        with NgmClient.connect(args.connect, args.map_id, connect_timeout_s=args.timeout) as ngm:
            reply = ngm.status(timeout_s=args.timeout)
    except NgmError as exc:
        print(f"ngm-service status: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    print(reply.model_dump_json(indent=2))
    return 0
