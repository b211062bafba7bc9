"""Chaincode as a service: TLS material of the peer-to-chaincode-server link, and the packages."""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import tarfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

if TYPE_CHECKING:
    from cryptography import x509

from .layout import CHAINCODE_VERSION


def chaincode_tls(out: Path, hosts: tuple[str, ...] = ("localhost", "127.0.0.1")) -> dict[str, Path]:
    """TLS material for the peer -> chaincode-server link (chaincode as a service).

    A small ECDSA P-256 CA, a server certificate naming ``hosts`` (IP addresses or
    DNS names of the Python chaincode servers) and a client certificate the peers present
    (mutual TLS). Generated with ``cryptography``: cryptogen has no notion of a
    chaincode server identity.
    """
    import datetime as _dt

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out.mkdir(parents=True, exist_ok=True)
    now = _dt.datetime.now(_dt.timezone.utc) - _dt.timedelta(minutes=5)
    until = now + _dt.timedelta(days=3650)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "uwbledger chaincode"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name("chaincode-tls-ca")).issuer_name(name("chaincode-tls-ca"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))

    def leaf(cn: str, usage: x509.ObjectIdentifier) -> tuple[bytes, bytes]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(name(cn)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
                .add_extension(x509.SubjectAlternativeName([_san(h) for h in hosts]), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        return cert.public_bytes(serialization.Encoding.PEM), pem_key(key)

    files = {"ca": out / "ca.crt", "server_cert": out / "server.crt", "server_key": out / "server.key",
             "client_cert": out / "client.crt", "client_key": out / "client.key"}
    files["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    cert, key = leaf("chaincode-server", ExtendedKeyUsageOID.SERVER_AUTH)
    files["server_cert"].write_bytes(cert)
    files["server_key"].write_bytes(key)
    cert, key = leaf("peer-chaincode-client", ExtendedKeyUsageOID.CLIENT_AUTH)
    files["client_cert"].write_bytes(cert)
    files["client_key"].write_bytes(key)
    for k in ("server_key", "client_key"):
        files[k].chmod(0o600)
    return files


def _san(host: str) -> "x509.GeneralName":
    """A subject alternative name for ``host``: an IP address entry if it is one, else a DNS name."""
    import ipaddress

    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def ccaas_package(name: str, address: str, dest: Path, tls: dict[str, Path] | None) -> tuple[str, str]:
    """Write a chaincode-as-a-service package; returns (label, package id).

    The tar members have fixed mtimes, so the id only changes with connection.json.
    """
    label = f"{name}_{CHAINCODE_VERSION}"
    conn: dict[str, Any] = {"address": address, "dial_timeout": "10s", "tls_required": tls is not None}
    if tls is not None:
        conn.update({
            "client_auth_required": True,
            "root_cert": tls["ca"].read_text(),
            "client_cert": tls["client_cert"].read_text(),
            "client_key": tls["client_key"].read_text(),
        })
    connection = json.dumps(conn, indent=2).encode()
    metadata = json.dumps({"type": "ccaas", "label": label}).encode()

    def tar_bytes(files: Iterable[tuple[str, bytes]]) -> bytes:
        buf = io.BytesIO()
        # gzip header mtime fixed to 0 so the package id is stable across runs
        with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0) as gz:
            with tarfile.open(fileobj=gz, mode="w") as tar:
                for fname, data in files:
                    info = tarfile.TarInfo(fname)
                    info.size = len(data)
                    info.mode = 0o644
                    info.mtime = 0
                    tar.addfile(info, io.BytesIO(data))
        return buf.getvalue()

    code = tar_bytes([("connection.json", connection)])
    pkg = tar_bytes([("metadata.json", metadata), ("code.tar.gz", code)])
    dest.write_bytes(pkg)
    return label, f"{label}:{hashlib.sha256(pkg).hexdigest()}"
