"""Zenoh sessions of the service: hermetic configs, the embedded router, bound locators.

Every config sets the mode, turns multicast and gossip scouting off unless asked, and lists its
listen and connect endpoints explicitly (the library defaults listen on every interface and
join UDP multicast; see notes/zenoh.md §8 P1).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from typing import Any

import zenoh

from ngm_schemas import MapKeys
from ngm_service.transport.access import acl_settings
from ngm_service.transport.config import TransportConfig
from ngm_service.transport.security import check_endpoints, zenoh_settings

logger = logging.getLogger(__name__)


def hermetic_config(
    mode: str,
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    multicast_scouting: bool = False,
    adminspace: bool = False,
    connect_timeout_ms: int | None = None,
    extra: dict[str, Any] | None = None,
) -> zenoh.Config:
    """A Zenoh config that opens exactly the sockets it names.

    Args:
        mode: ``router``, ``peer`` or ``client``.
        listen: Listen endpoints, e.g. ``["tcp/127.0.0.1:7447"]``.
        connect: Endpoints to connect to.
        multicast_scouting: Join UDP multicast scouting (off by default).
        adminspace: Enable the read-only admin space (used to read the bound port).
        connect_timeout_ms: How long ``open`` waits for a connect endpoint (-1: for ever).
        extra: More ``key: value`` settings (values are JSON-encoded).

    Returns:
        The config.
    """
    cfg = zenoh.Config()
    settings: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": multicast_scouting,
        "scouting/gossip/enabled": False,
        "scouting/delay": 0,
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
    }
    if adminspace:
        settings["adminspace/enabled"] = True
    if connect_timeout_ms is not None and connect:
        settings["connect/timeout_ms"] = connect_timeout_ms
        settings["connect/retry"] = {
            "period_init_ms": 100,
            "period_max_ms": 1000,
            "period_increase_factor": 2,
        }
    settings.update(extra or {})
    for key, value in settings.items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


MAX_MESSAGE_BYTES = 88 << 20
"""Largest message the embedded router takes: the largest valid request is a 4096x3072
keyframe (85 MiB, ``limits.KEYFRAME_MAX_BYTES``). Zenoh's default is 1 GiB, and the router
buffers a message's fragments up to this bound before it drops one that is too large."""
ACCEPT_PENDING = 1000
"""Connections the router keeps in the handshake at once (Zenoh's default: 100)."""
ACCEPT_TIMEOUT_MS = 2000
"""How long a connection may take to finish the handshake (Zenoh's default: 10 s), so that
idle or unauthenticated sockets cannot hold the pending slots and lock valid clients out."""


def door_limits() -> dict[str, Any]:
    """Zenoh settings that bound what one peer may cost the embedded router."""
    return {
        "transport/link/rx/max_message_size": MAX_MESSAGE_BYTES,
        "transport/unicast/accept_pending": ACCEPT_PENDING,
        "transport/unicast/accept_timeout": ACCEPT_TIMEOUT_MS,
    }


def open_service_session(cfg: TransportConfig) -> zenoh.Session:
    """Open the service's session: an embedded router, or a client of an existing router.

    Args:
        cfg: Transport settings (``mode`` router: listen on ``cfg.listen``; client/peer:
            connect to ``cfg.connect`` and wait for it).

    Returns:
        The open session.

    Raises:
        ValueError: Client or peer mode without connect endpoints.
    """
    check_endpoints(cfg.listen if cfg.mode == "router" else (), cfg.auth, cfg.tls)
    security = zenoh_settings(cfg.tls, cfg.auth)
    if cfg.mode == "router":
        security.update(door_limits())
        if cfg.access is not None:
            security.update(acl_settings(MapKeys(cfg.map_id), cfg.access))
    if cfg.mode == "router":
        any_port = any(ep.rsplit(":", 1)[-1] == "0" for ep in cfg.listen)
        zcfg = hermetic_config(
            "router",
            listen=cfg.listen,
            connect=cfg.connect,
            multicast_scouting=cfg.multicast_scouting,
            adminspace=any_port,
            connect_timeout_ms=-1 if cfg.connect else None,
            extra=security,
        )
    else:
        if not cfg.connect:
            raise ValueError(f"transport mode {cfg.mode!r} needs at least one connect endpoint")
        zcfg = hermetic_config(
            cfg.mode,
            connect=cfg.connect,
            multicast_scouting=cfg.multicast_scouting,
            connect_timeout_ms=-1,
            extra=security,
        )
    session = zenoh.open(zcfg)
    logger.info("zenoh %s session %s open", cfg.mode, session.zid())
    return session


def bound_locators(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """The locators a router session listens on (needs the admin space when port 0 was asked).

    Args:
        session: A router session opened with ``adminspace`` enabled.
        timeout_s: Longest wait for the local admin-space reply.

    Returns:
        Locators such as ``["tcp/127.0.0.1:39061"]``; empty when the admin space is off.
    """
    for reply in session.get(f"@/{session.zid()}/router", timeout=timeout_s):
        if reply.ok is not None:
            return list(json.loads(reply.ok.payload.to_string()).get("locators", []))
    return []
