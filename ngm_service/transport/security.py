"""Access control of the Zenoh sessions: TLS links and user/password authentication.

The service builds the Zenoh config itself, so both are plain settings
(``transport.tls`` / ``transport.auth``) that map 1:1 onto Zenoh's keys
``transport/link/tls/*`` and ``transport/auth/usrpwd/*`` (key names checked against
``str(zenoh.Config())`` of eclipse-zenoh 1.10.2). Both default to off: the default service
listens on loopback only, and refuses to listen beyond it without authentication unless told
``--insecure`` (``transport.auth.insecure``). See docs/deployment.md.
"""

from __future__ import annotations

import ipaddress
import logging
import stat
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, SecretStr, model_validator

from ngm_service.core.redact import register_secret

logger = logging.getLogger(__name__)


class InsecureListenError(ValueError):
    """Listen endpoints beyond loopback without authentication, and no ``--insecure``."""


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
    insecure: bool = False
    """Listen beyond loopback without authentication all the same (``serve --insecure``):
    anyone who reaches the port may send keyframes and reset the map. Only for a network
    that is trusted as a whole (e.g. a private container network); ignored with
    ``dictionary_file``."""

    @model_validator(mode="after")
    def _one_password(self) -> AuthConfig:
        if self.password is not None and self.password_file is not None:
            raise ValueError("auth: set password or password_file, not both")
        has_pw = self.password is not None or self.password_file is not None
        if (self.user is None) == has_pw:
            raise ValueError("auth: set user together with password or password_file")
        if self.password is not None:
            register_secret(self.password.get_secret_value())  # kept out of every log line
        return self

    def secret(self) -> str | None:
        """The password (read from ``password_file`` when that is set; a file that other
        users may read is warned about)."""
        if self.password_file is not None:
            warn_if_shared(self.password_file)
            lines = self.password_file.read_text().splitlines()
            password = lines[0].strip() if lines else ""
            register_secret(password)
            return password
        return None if self.password is None else self.password.get_secret_value()


def warn_if_shared(path: Path) -> bool:
    """Warn when a file that holds passwords may be read by its group or every user.

    Returns:
        Whether it was warned about (False also when it cannot be stat'ed: reading it then
        fails with the real reason).
    """
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
    except OSError:
        return False
    if not mode & 0o077:
        return False
    who = "every user" if mode & 0o007 else "its group"
    logger.warning(
        "password file %s has mode %04o: %s may read it; run: chmod 600 %s", path, mode, who, path
    )
    return True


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
            warn_if_shared(auth.dictionary_file)
            out["transport/auth/usrpwd/dictionary_file"] = str(auth.dictionary_file)
    return out


_LOCAL_PROTOCOLS = ("unixsock-stream/", "unixpipe/", "vsock/")


def _is_loopback(endpoint: str) -> bool:
    if endpoint.startswith(_LOCAL_PROTOCOLS):
        return True
    address = endpoint.split("/", 1)[-1].split("?", 1)[0].split("#", 1)[0]
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def exposed_endpoints(listen: Sequence[str]) -> list[str]:
    """The listen endpoints that other hosts may reach (not loopback, not a local socket)."""
    return [ep for ep in listen if not _is_loopback(ep)]


def _authenticates(auth: AuthConfig | None, tls: TlsConfig | None) -> bool:
    """Whether the embedded router checks who connects (usrpwd users, or client certificates)."""
    has_users = auth is not None and auth.dictionary_file is not None
    return has_users or (tls is not None and tls.enable_mtls)


def refuse_unauthenticated(
    listen: Sequence[str], auth: AuthConfig | None, tls: TlsConfig | None = None
) -> None:
    """Refuse listen endpoints beyond loopback without authentication, unless ``insecure``.

    Args:
        listen: Listen endpoints of the embedded router (empty when it opens none).
        auth: User/password settings, or None.
        tls: TLS settings, or None (mutual TLS authenticates clients too).

    Raises:
        InsecureListenError: Naming the endpoints and the two ways out.
    """
    exposed = exposed_endpoints(listen)
    if not exposed or _authenticates(auth, tls) or (auth is not None and auth.insecure):
        return
    raise InsecureListenError(
        f"refusing to listen on {', '.join(exposed)} without authentication: anyone who "
        "reaches it could send keyframes and reset the map. Set transport.auth.dictionary_file "
        "(user:password lines; or mutual TLS, docs/deployment.md), listen on loopback "
        "(tcp/127.0.0.1:7447), or pass --insecure (transport.auth.insecure: true, "
        "NGM_TRANSPORT__AUTH__INSECURE=true) if every host on that network is trusted"
    )


def check_endpoints(
    listen: Sequence[str], auth: AuthConfig | None, tls: TlsConfig | None = None
) -> None:
    """Refuse unauthenticated listen endpoints beyond loopback (`refuse_unauthenticated`);
    warn about ``--insecure`` ones and about those without TLS.

    Args:
        listen: Listen endpoints of the embedded router.
        auth: User/password settings, or None.
        tls: TLS settings, or None.

    Raises:
        InsecureListenError: See `refuse_unauthenticated`.
    """
    refuse_unauthenticated(listen, auth, tls)
    exposed = exposed_endpoints(listen)
    if exposed and not _authenticates(auth, tls):
        logger.warning(
            "listening on %s without authentication (--insecure): anyone who reaches it may "
            "send keyframes and reset the map",
            exposed,
        )
    if exposed and not all(ep.startswith(("tls/", "quic/")) for ep in exposed):
        logger.warning("listening on %s without TLS: traffic is in clear text", exposed)
