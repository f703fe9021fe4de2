"""``NgmServer``: the Zenoh face of the engine (DESIGN.md §3).

Queryables use bounded ``FifoChannel`` handlers; receive threads drain them, call the request's
handler and answer every query exactly once, inside ``with query:``, with ``reply`` on the
query's key or ``reply_err`` carrying a msgpack ``ErrorReply``. Frame poses arrive as puts on a
bounded subscriber; map events leave as puts through a bounded queue and their own thread, so
the engine worker never waits on the network. A liveliness token marks the service as up.

Example:
    >>> server = NgmServer(session, engine, TransportConfig(), info)   # doctest: +SKIP
    >>> server.start()                                                 # doctest: +SKIP
    >>> server.close()                                                 # doctest: +SKIP
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from ngm_schemas import ENCODING, FrameMsg, MapKeys, SchemaError, decode, encode
from ngm_service.core.errors import InvalidInput, NotReady, Overloaded
from ngm_service.engine import EngineEvent, MappingEngine, SetFramePose
from ngm_service.transport import convert
from ngm_service.transport.config import TransportConfig
from ngm_service.transport.errors import to_error_reply
from ngm_service.transport.handlers import Handlers, ServiceInfo
from ngm_service.transport.limits import payload_limit

logger = logging.getLogger(__name__)

Handler = Callable[[bytes], bytes]
_EVENT_QUEUE = 64
SLOW_RECEIVE_THREADS = 4
"""Receive threads of the mesh and of the render key: each waits for its request's reply, so
one of them would hold every other client's mesh (or render) behind the one in progress; the
engine queues them (``engine.slow_queue_size``) and bounds their cost and duration."""
_FRAME_WARN_S = 10.0
"""Least seconds between two warnings about invalid frame poses."""


class NgmServer:
    """Declares the map's keys on a session and serves them from receive threads.

    Args:
        session: An open Zenoh session (the embedded router or a client of one).
        engine: The running engine.
        cfg: Transport settings (map id, channel size, receive threads).
        info: Facts for status replies and request limits.
    """

    def __init__(
        self,
        session: zenoh.Session,
        engine: MappingEngine,
        cfg: TransportConfig,
        info: ServiceInfo,
    ) -> None:
        self.session = session
        self.engine = engine
        self.cfg = cfg
        self.keys = MapKeys(cfg.map_id)
        self.handlers = Handlers(engine, info)
        self._entities: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._events: queue.Queue[EngineEvent | None] = queue.Queue(_EVENT_QUEUE)
        self._tokens: list[Any] = []
        self._closed = threading.Event()
        self._frame_warned_s = float("-inf")

    def routes(self) -> dict[str, tuple[Handler, int]]:
        """Key -> (handler, receive threads)."""
        h, n = self.handlers, self.cfg.receive_threads
        k = self.keys
        return {
            k.keyframe: (h.keyframe, n),
            k.graph: (h.graph, 1),
            k.sdf: (h.sdf, self.cfg.sdf_receive_threads),
            k.mesh: (h.mesh, SLOW_RECEIVE_THREADS),
            k.render: (h.render, SLOW_RECEIVE_THREADS),
            k.status: (h.status, 1),
            k.save: (h.save, 1),
            k.reset: (h.reset, 1),
        }

    def start(self) -> None:
        """Declare every queryable, the frame subscriber, the event publisher and the token."""
        for key, (handler, threads) in self.routes().items():
            qbl = self.session.declare_queryable(
                key, zenoh.handlers.FifoChannel(self.cfg.channel_size), complete=True
            )
            self._entities.append(qbl)
            for i in range(threads):
                self._spawn(
                    f"ngm-rx-{key.rsplit('/', 1)[-1]}-{i}", self._serve, qbl.handler, key, handler
                )
        sub = self.session.declare_subscriber(
            self.keys.frame, zenoh.handlers.FifoChannel(self.cfg.channel_size)
        )
        self._entities.append(sub)
        self._spawn("ngm-rx-frame", self._frames, sub.handler)
        self._entities.append(
            self.session.liveliness().declare_subscriber(
                self.keys.writers, self._writer_token, history=True
            )
        )
        self._spawn("ngm-events", self._publish_events)
        self.engine.set_event_callback(self.on_event)
        live = self.session.liveliness()
        self._tokens = [
            live.declare_token(self.keys.service(str(self.session.zid()))),  # who answers
            live.declare_token(self.keys.alive),
        ]
        logger.info("serving map %r under %s/**", self.cfg.map_id, self.keys.prefix)

    def close(self, timeout_s: float = 10.0) -> None:
        """Withdraw the token, stop accepting requests, finish the ones in flight.

        Args:
            timeout_s: Longest wait for each receive thread.
        """
        if self._closed.is_set():
            return
        self._closed.set()
        self.engine.set_event_callback(None)
        for token in self._tokens:
            token.undeclare()
        self._tokens = []
        for entity in self._entities:
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # session already closed: nothing left to undeclare
                logger.debug("undeclare: %s", exc)
        self._events.put(None)
        for t in self._threads:
            t.join(timeout_s)
        self._entities.clear()
        self._threads.clear()

    # ---- threads --------------------------------------------------------------------------

    def _spawn(self, name: str, target: Callable[..., None], *args: Any) -> None:
        t = threading.Thread(target=target, args=args, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _serve(self, channel: Any, key: str, handler: Handler) -> None:
        while True:
            try:
                query = channel.recv()
            except zenoh.ZError:  # channel closed: the queryable was undeclared
                return
            answer(query, handler, key)

    def _frames(self, channel: Any) -> None:
        while True:
            try:
                sample = channel.recv()
            except zenoh.ZError:
                return
            try:
                msg = decode(sample.payload.to_bytes(), FrameMsg)
            except SchemaError as exc:  # e.g. a rotation beyond ROTATION_TOL: drop it
                self._invalid_frame(exc)
                continue
            try:
                T_W_C, timestamp_s = convert.frame_from_wire(msg)
                self.engine.submit(SetFramePose(T_W_C, timestamp_s))
            except (Overloaded, NotReady) as exc:  # best effort: drop it
                logger.debug("frame pose dropped: %s", exc)
            except Exception:  # a frame pose is never worth this thread
                logger.exception("frame pose dropped")

    def _invalid_frame(self, exc: SchemaError) -> None:
        """Log a refused frame pose: a warning at most every ``_FRAME_WARN_S``, else debug.

        A front-end with a broken pose sends one per frame; a warning for each would flood
        the log, none at all would hide why its frames never count.
        """
        now = time.monotonic()
        if now - self._frame_warned_s >= _FRAME_WARN_S:
            self._frame_warned_s = now
            logger.warning("frame pose dropped (invalid): %s", exc)
        else:
            logger.debug("frame pose dropped (invalid): %s", exc)

    def _writer_token(self, sample: zenoh.Sample) -> None:
        """A writer's liveliness token came or went: its hold on the writer lease."""
        writer = str(sample.key_expr).rsplit("/", 1)[-1]
        self.engine.writer_presence(writer, sample.kind == zenoh.SampleKind.PUT)

    def on_event(self, event: EngineEvent) -> None:
        """Engine callback (worker thread): queue the event, drop it if the queue is full."""
        try:
            self._events.put_nowait(event)
        except queue.Full:
            logger.debug("map event dropped (queue full)")

    def _publish_events(self) -> None:
        while True:
            event = self._events.get()
            if event is None:
                return
            msg = convert.event_to_wire(event)
            if msg is None:
                continue
            try:
                self.session.put(
                    self.keys.events,
                    encode(msg),
                    encoding=ENCODING,
                    congestion_control=zenoh.CongestionControl.DROP,
                    priority=zenoh.Priority.DATA_LOW,
                )
            except zenoh.ZError as exc:
                logger.debug("map event not published: %s", exc)


def answer(query: zenoh.Query, handler: Handler, key: str) -> None:
    """Answer one query exactly once: ``reply`` with the handler's bytes, else ``reply_err``.

    Args:
        query: The received query (finalised on return).
        handler: Maps the request payload to the reply payload.
        key: The queryable's key, for logs.
    """
    with query:
        try:
            payload = b"" if query.payload is None else _bounded_bytes(query.payload, key)
            out = handler(payload)
        except Exception as exc:  # every failure becomes an ErrorReply; none goes unanswered
            _reply_err(query, exc, key)
            return
        try:
            query.reply(query.key_expr, out, encoding=ENCODING)
        except zenoh.ZError as exc:
            logger.warning("reply on %s failed: %s", key, exc)


def _bounded_bytes(payload: zenoh.ZBytes, key: str) -> bytes:
    """The payload's bytes, unless it is larger than the key takes (checked before the copy).

    Raises:
        InvalidInput: Too large; names the size and the limit.
    """
    size, limit = len(payload), payload_limit(key)
    if size > limit:
        raise InvalidInput(f"payload: {size} bytes exceed the limit of {key} ({limit} bytes)")
    return payload.to_bytes()


def _reply_err(query: zenoh.Query, exc: Exception, key: str) -> None:
    reply = to_error_reply(exc, key=key)
    logger.debug("%s -> %s: %s", key, reply.code.value, reply.message)
    try:
        query.reply_err(encode(reply), encoding=ENCODING)
    except zenoh.ZError as err:
        logger.warning("reply_err on %s failed: %s", key, err)
