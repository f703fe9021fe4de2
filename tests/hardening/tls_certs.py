"""A throw-away CA and a server certificate for 127.0.0.1/localhost (TLS tests).

Uses the ``cryptography`` package when it is installed, else the ``openssl`` command; callers
skip when ``make_certs`` returns None.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

_EXT = "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
_EC = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


def _openssl(folder: Path) -> None:
    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True, timeout=30)

    run("req", "-x509", *_EC, "-keyout", "ca.key", "-out", "ca.pem", "-days", "1",
        "-subj", "/CN=ngm-test-ca")  # fmt: skip
    run("req", *_EC, "-keyout", "key.pem", "-out", "srv.csr", "-subj", "/CN=localhost")
    (folder / "ext.cnf").write_text(_EXT)
    run("x509", "-req", "-in", "srv.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", "cert.pem", "-days", "1", "-extfile", "ext.cnf")  # fmt: skip


def _cryptography(folder: Path) -> None:
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.timezone.utc)
    day = datetime.timedelta(days=1)

    def builder(
        subject: str, issuer: str, key: ec.EllipticCurvePrivateKey
    ) -> x509.CertificateBuilder:
        return (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
            .issuer_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, issuer)]))
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - day)
            .not_valid_after(now + day)
        )

    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    ca = builder("ngm-test-ca", "ngm-test-ca", ca_key).add_extension(
        x509.BasicConstraints(ca=True, path_length=None), critical=True
    )
    san = x509.SubjectAlternativeName(
        [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    )
    cert = builder("localhost", "ngm-test-ca", key).add_extension(san, critical=False)
    pem = serialization.Encoding.PEM
    (folder / "ca.pem").write_bytes(ca.sign(ca_key, hashes.SHA256()).public_bytes(pem))
    (folder / "cert.pem").write_bytes(cert.sign(ca_key, hashes.SHA256()).public_bytes(pem))
    pkcs8, plain = serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    (folder / "key.pem").write_bytes(key.private_bytes(pem, pkcs8, plain))


def make_certs(folder: Path) -> tuple[Path, Path, Path] | None:
    """Write ``ca.pem``, ``cert.pem``, ``key.pem`` into ``folder``.

    Returns:
        (CA, server certificate, server key), or None when no tool can make them.
    """
    try:
        import cryptography  # noqa: F401

        _cryptography(folder)
    except ImportError:
        if shutil.which("openssl") is None:
            return None
        _openssl(folder)
    return folder / "ca.pem", folder / "cert.pem", folder / "key.pem"
