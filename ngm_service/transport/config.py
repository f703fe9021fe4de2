"""Settings of the Zenoh transport."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ngm_service.transport.access import AccessConfig
from ngm_service.transport.security import AuthConfig, TlsConfig


class TransportConfig(BaseModel):
    """Zenoh session, key space and request limits."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    map_id: str = Field("default", pattern=r"^[a-z0-9_-]{1,64}$")
    """Map id: keys live under ngm/<map_id>/."""
    mode: Literal["router", "client", "peer"] = "router"
    """router: open an embedded router; client: join a router given by connect."""
    listen: list[str] = ["tcp/127.0.0.1:7447"]
    """Listen endpoints of the embedded router (loopback only unless configured)."""
    connect: list[str] = []
    """Router endpoints to join (client mode)."""
    multicast_scouting: bool = False
    """Multicast scouting (off: hermetic by default)."""
    max_query_points: int = Field(4_000_000, ge=1)
    """Largest SDF query accepted, points."""
    receive_threads: int = Field(2, ge=1, le=16)
    """Threads that decode and validate keyframe requests (SDF: ``sdf_receive_threads``; the
    other keys have one each)."""
    sdf_receive_threads: int = Field(8, ge=1, le=64)
    """Threads serving SDF requests: each waits for its answer, so this bounds the SDF queries
    in the engine at once; concurrent ones are evaluated together (engine.query_batch_points).
    Each may hold one decoded request: up to ``max_query_points`` x 12 bytes (48 MB)."""
    channel_size: int = Field(64, ge=1)
    """Bound of every FifoChannel handler."""
    ingest_timeout_s: float = Field(30.0, gt=0)
    """Longest engine wait of an ingest or admin request, s (lockstep acks wait for training)."""
    tls: TlsConfig | None = None
    """TLS of the links (use ``tls/`` endpoints); None: plain TCP (docs/deployment.md)."""
    auth: AuthConfig | None = None
    """Zenoh user/password authentication; None: none (loopback-only default)."""
    access: AccessConfig | None = None
    """Roles of the map (reader / writer / admin), enforced by the embedded router's access
    control; needs authentication (``auth.dictionary_file`` or mutual TLS). None: every
    session that may connect may do everything (transport/access.py)."""

    @model_validator(mode="after")
    def _roles_need_identities(self) -> TransportConfig:
        if self.access is None or self.mode != "router":
            return self
        has_users = self.auth is not None and self.auth.dictionary_file is not None
        has_certs = self.tls is not None and self.tls.enable_mtls  # client certificates
        if not (has_users or has_certs):
            raise ValueError(
                "transport.access: roles need authenticated identities: set "
                "transport.auth.dictionary_file (usrpwd) or tls.enable_mtls (client certificates)"
            )
        return self

    @model_validator(mode="after")
    def _tls_endpoints(self) -> TransportConfig:
        endpoints = [*self.listen, *self.connect]
        if any(ep.startswith("tls/") for ep in endpoints) and self.tls is None:
            raise ValueError("tls/ endpoints need transport.tls")
        listens_tls = self.mode == "router" and any(ep.startswith("tls/") for ep in self.listen)
        if listens_tls and (self.tls is None or self.tls.listen_certificate is None):
            raise ValueError("tls/ listen endpoints need tls.listen_certificate and key")
        return self
