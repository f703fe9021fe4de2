"""Access control of the Zenoh sessions: TLS links and user/password authentication.

The service builds the Zenoh config itself, so both are plain settings
(``transport.tls`` / ``transport.auth``) that map 1:1 onto Zenoh's keys
``transport/link/tls/*`` and ``transport/auth/usrpwd/*`` (key names checked against
``str(zenoh.Config())`` of eclipse-zenoh 1.10.2). Both default to off: the default service
listens on loopback only. See docs/deployment.md.
"""

from __future__ import annotations

import ipaddress
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, SecretStr, model_validator

logger = logging.getLogger(__name__)


class TlsConfig(BaseModel):
    """TLS of the Zenoh links (endpoints ``tls/<host>:<port>``); files are PEM."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    root_ca_certificate: Path | None = None
    """CA that signed the peer's certificate (clients and routers that connect)."""
    listen_certificate: Path | None = None
    """Certificate the embedded router presents on its ``tls/`` listen endpoints."""
    listen_private_key: Path | None = None
    """Private key of ``listen_certificate``."""
    connect_certificate: Path | None = None
    """Certificate presented when connecting (mutual TLS only)."""
    connect_private_key: Path | None = None
    """Private key of ``connect_certificate``."""
    enable_mtls: bool = False
    """Require and verify a client certificate (mutual TLS)."""
    verify_name_on_connect: bool = True
    """Check that the router's certificate names the host connected to."""

    @model_validator(mode="after")
    def _pairs(self) -> TlsConfig:
        for cert, key in (("listen_certificate", "listen_private_key"),
                          ("connect_certificate", "connect_private_key")):  # fmt: skip
            if (getattr(self, cert) is None) != (getattr(self, key) is None):
                raise ValueError(f"tls: set {cert} and {key} together")
        return self


class AuthConfig(BaseModel):
    """Zenoh user/password authentication (``usrpwd``)."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    user: str | None = None
    """User this session authenticates as (a client, or a router joining another)."""
    password: SecretStr | None = None
    """Its password (prefer ``password_file``)."""
    password_file: Path | None = None
    """File whose first line is the password."""
    dictionary_file: Path | None = None
    """Router side: ``user:password`` lines of the accepted users; others are refused."""

    @model_validator(mode="after")
    def _one_password(self) -> AuthConfig:
        if self.password is not None and self.password_file is not None:
            raise ValueError("auth: set password or password_file, not both")
        has_pw = self.password is not None or self.password_file is not None
        if (self.user is None) == has_pw:
            raise ValueError("auth: set user together with password or password_file")
        return self

    def secret(self) -> str | None:
        """The password (read from ``password_file`` when that is set)."""
        if self.password_file is not None:
            lines = self.password_file.read_text().splitlines()
            return lines[0].strip() if lines else ""
        return None if self.password is None else self.password.get_secret_value()


def zenoh_settings(tls: TlsConfig | None, auth: AuthConfig | None) -> dict[str, Any]:
    """The Zenoh config keys of ``tls`` and ``auth`` (empty when both are None).

    Args:
        tls: TLS settings, or None.
        auth: User/password settings, or None.

    Returns:
        ``{"transport/link/tls/...": value, "transport/auth/usrpwd/...": value}``.
    """
    out: dict[str, Any] = {}
    if tls is not None:
        for name in ("root_ca_certificate", "listen_certificate", "listen_private_key",
                     "connect_certificate", "connect_private_key"):  # fmt: skip
            value = getattr(tls, name)
            if value is not None:
                out[f"transport/link/tls/{name}"] = str(value)
        out["transport/link/tls/enable_mtls"] = tls.enable_mtls
        out["transport/link/tls/verify_name_on_connect"] = tls.verify_name_on_connect
    if auth is not None:
        if auth.user is not None:
            out["transport/auth/usrpwd/user"] = auth.user
            out["transport/auth/usrpwd/password"] = auth.secret()
        if auth.dictionary_file is not None:
            out["transport/auth/usrpwd/dictionary_file"] = str(auth.dictionary_file)
    return out


def _is_loopback(endpoint: str) -> bool:
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_endpoints(listen: Sequence[str], auth: AuthConfig | None) -> None:
    """Warn about listen endpoints off loopback that lack authentication or TLS.

    Args:
        listen: Listen endpoints of the embedded router.
        auth: User/password settings, or None.
    """
    exposed = [ep for ep in listen if not _is_loopback(ep)]
    if exposed and (auth is None or auth.dictionary_file is None):
        logger.warning("listening on %s without user/password authentication", exposed)
    if exposed and not all(ep.startswith(("tls/", "quic/")) for ep in exposed):
        logger.warning("listening on %s without TLS: traffic is in clear text", exposed)
