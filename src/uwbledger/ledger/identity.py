"""Organisations, certificate authorities and identities (X.509, ECDSA P-256).

Shaped like a Fabric MSP with NodeOUs enabled: each organisation has its own CA
(self-signed root), and issues identities whose subject carries ``O=<org>``,
``OU=<role>`` (``admin``, ``client``, ``peer``) and ``CN=<user>@<org>``. The
contracts read the role from the ``OU`` exactly as they would from a Fabric
certificate.

Files (under ``<ledger dir>/crypto``)::

    <Org>/ca/cert.pem, <Org>/ca/key.pem
    <Org>/users/<user>/cert.pem, <Org>/users/<user>/key.pem

Private keys are stored unencrypted (mode 0600): this is a development /
single-host ledger, like Fabric's ``cryptogen`` output. Organisation and user
names must be safe identifiers (:data:`uwbledger.errors.SAFE_NAME_PATTERN`);
every file is created new (never written through an existing file or link) and
must resolve inside the crypto folder.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from uwbledger.errors import UwbledgerError, is_safe_name
from uwbledger.files import OutputError, confined, write_exclusive

_ECDSA = ec.ECDSA(hashes.SHA256())
_VALIDITY = _dt.timedelta(days=3650)


class CryptoCounts:
    """How many ECDSA signatures / verifications this process made through this module.

    Read by ``uwbledger bench ledger`` (signatures and verifies per tick); an
    integer increment per operation, next to a ~40-110 us ECDSA operation.
    """

    __slots__ = ("signs", "verifies")

    def __init__(self) -> None:
        self.signs = 0
        self.verifies = 0

    def snapshot(self) -> tuple[int, int]:
        return self.signs, self.verifies


COUNTS = CryptoCounts()


class IdentityError(UwbledgerError):
    """An identity is unknown, malformed or not issued by a known organisation CA."""


@dataclass(frozen=True)
class Identity:
    """A signing identity: ``label`` like ``"Org1/client"``."""

    label: str
    org: str
    msp_id: str
    role: str  #: NodeOU: ``admin``, ``client`` or ``peer``
    cert_pem: bytes
    key: ec.EllipticCurvePrivateKey

    def sign(self, data: bytes) -> bytes:
        """DER ECDSA-SHA256 signature of ``data``."""
        COUNTS.signs += 1
        return self.key.sign(data, _ECDSA)

    @property
    def cert_hash(self) -> str:
        return hashlib.sha256(self.cert_pem).hexdigest()


@dataclass(frozen=True)
class OrgCA:
    name: str
    msp_id: str
    cert_pem: bytes
    key: ec.EllipticCurvePrivateKey


def _name(org: str, ou: str | None, cn: str) -> x509.Name:
    attrs = [x509.NameAttribute(NameOID.ORGANIZATION_NAME, org)]
    if ou:
        attrs.append(x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, ou))
    attrs.append(x509.NameAttribute(NameOID.COMMON_NAME, cn))
    return x509.Name(attrs)


def _check_name(what: str, value: str) -> None:
    if not is_safe_name(value):
        raise IdentityError(f"{what} {value!r} is not a safe identifier (letters, digits, '.', '_', '-'; "
                            f"starting with a letter or digit; at most 64 characters)")


def create_ca(org: str, msp_id: str, *, now: _dt.datetime | None = None) -> OrgCA:
    """A new self-signed ECDSA P-256 root CA for organisation ``org``."""
    _check_name("organisation name", org)
    _check_name("MSP id", msp_id)
    now = now or _dt.datetime.now(_dt.timezone.utc)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = _name(org, None, f"ca.{org.lower()}")
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject).issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _dt.timedelta(days=1)).not_valid_after(now + _VALIDITY)
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return OrgCA(org, msp_id, cert.public_bytes(serialization.Encoding.PEM), key)


def issue_identity(ca: OrgCA, user: str, role: str, *, now: _dt.datetime | None = None) -> Identity:
    """Issue a new identity ``<org>/<user>`` with NodeOU ``role`` signed by ``ca``."""
    if role not in ("admin", "client", "peer"):
        raise IdentityError(f"role must be admin, client or peer, got {role!r}")
    _check_name("user name", user)
    now = now or _dt.datetime.now(_dt.timezone.utc)
    key = ec.generate_private_key(ec.SECP256R1())
    ca_cert = x509.load_pem_x509_certificate(ca.cert_pem)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(ca.name, role, f"{user}@{ca.name.lower()}"))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _dt.timedelta(days=1)).not_valid_after(now + _VALIDITY)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False)
        .sign(ca.key, hashes.SHA256())
    )
    return Identity(f"{ca.name}/{user}", ca.name, ca.msp_id, role,
                    cert.public_bytes(serialization.Encoding.PEM), key)


# -- files -----------------------------------------------------------------

def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _write(root: Path, parts: tuple[str, ...], data: bytes, private: bool = False) -> None:
    try:
        write_exclusive(confined(root, *parts), data, 0o600 if private else 0o644)
    except OutputError as exc:
        raise IdentityError(str(exc)) from None


def save_ca(root: Path, ca: OrgCA) -> None:
    """Write ``<org>/ca/cert.pem`` and ``key.pem`` (0600) as new files under ``root``."""
    _check_name("organisation name", ca.name)
    _write(root, (ca.name, "ca", "cert.pem"), ca.cert_pem)
    _write(root, (ca.name, "ca", "key.pem"), _key_pem(ca.key), private=True)


def save_identity(root: Path, ident: Identity) -> None:
    """Write ``<org>/users/<user>/cert.pem`` and ``key.pem`` (0600) as new files under ``root``."""
    org, user = ident.label.split("/", 1)
    _check_name("organisation name", org)
    _check_name("user name", user)
    _write(root, (org, "users", user, "cert.pem"), ident.cert_pem)
    _write(root, (org, "users", user, "key.pem"), _key_pem(ident.key), private=True)


def load_identity(root: Path, label: str, msp_id: str) -> Identity:
    """Load ``<org>/<user>`` from ``root`` (the ``crypto`` folder)."""
    if label.count("/") != 1:
        raise IdentityError(f"identity label must look like 'Org1/client', got {label!r}")
    org, user = label.split("/")
    if not (is_safe_name(org) and is_safe_name(user)):
        raise IdentityError(f"no identity {label!r}: organisation and user must be safe identifiers")
    folder = root / org / "users" / user
    try:
        cert_pem = (folder / "cert.pem").read_bytes()
        key_pem = (folder / "key.pem").read_bytes()
    except FileNotFoundError:
        raise IdentityError(f"no identity {label!r} in the ledger's crypto folder") from None
    except OSError as exc:
        raise IdentityError(f"identity {label!r} cannot be read: {exc.strerror or exc}") from None
    try:
        key = serialization.load_pem_private_key(key_pem, password=None)
    except (ValueError, TypeError, UnsupportedAlgorithm):
        raise IdentityError(f"identity {label!r}: {folder / 'key.pem'} is not a readable unencrypted "
                            f"PEM private key") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise IdentityError(f"{label}: key is not an EC key")
    try:
        role = cert_role(cert_pem)
    except ValueError:
        raise IdentityError(f"identity {label!r}: {folder / 'cert.pem'} is not a readable PEM certificate") from None
    return Identity(label, org, msp_id, role, cert_pem, key)


# -- verification ------------------------------------------------------------

@lru_cache(maxsize=256)
def _load_cert(cert_pem: bytes) -> x509.Certificate:
    return x509.load_pem_x509_certificate(cert_pem)


def cert_role(cert_pem: bytes) -> str:
    ous = _load_cert(cert_pem).subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)
    return str(ous[0].value) if ous else ""


@lru_cache(maxsize=256)
def _public_key(cert_pem: bytes) -> ec.EllipticCurvePublicKey | None:
    # Parsed once per certificate (a pure function of its bytes); None if not P-256.
    key = _load_cert(cert_pem).public_key()
    if not isinstance(key, ec.EllipticCurvePublicKey) or not isinstance(key.curve, ec.SECP256R1):
        return None
    return key


def public_key_of(cert_pem: bytes) -> ec.EllipticCurvePublicKey:
    key = _public_key(bytes(cert_pem))
    if key is None:
        raise IdentityError("certificate key is not ECDSA P-256")
    return key


def validity_of(cert_pem: bytes) -> tuple[_dt.datetime, _dt.datetime]:
    """(not valid before, not valid after) of a certificate, UTC."""
    cert = _load_cert(bytes(cert_pem))
    return cert.not_valid_before_utc, cert.not_valid_after_utc


def verify_issued_by(cert_pem: bytes, ca_pem: bytes, at: _dt.datetime | None = None) -> None:
    """Raise :class:`IdentityError` unless ``cert_pem`` is signed by CA ``ca_pem`` and valid at ``at``."""
    try:
        cert = _load_cert(bytes(cert_pem))
        ca = _load_cert(bytes(ca_pem))
    except ValueError as exc:
        raise IdentityError(f"certificate cannot be parsed: {exc}") from None
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise IdentityError(f"certificate {cert.subject.rfc4514_string()} is not issued by CA "
                            f"{ca.subject.rfc4514_string()}") from None
    if at is not None and not (cert.not_valid_before_utc <= at <= cert.not_valid_after_utc):
        raise IdentityError(f"certificate {cert.subject.rfc4514_string()} is not valid at {at.isoformat()}")


def verify_signature(cert_pem: bytes, signature: bytes, data: bytes) -> bool:
    """True if ``signature`` is a valid ECDSA-SHA256 signature of ``data`` by the cert's key."""
    COUNTS.verifies += 1
    try:
        public_key_of(bytes(cert_pem)).verify(bytes(signature), bytes(data), _ECDSA)
        return True
    except (InvalidSignature, ValueError, IdentityError):
        return False
