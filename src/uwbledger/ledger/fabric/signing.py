"""Client identities and ECDSA signing for Fabric (via ``cryptography``).

Fabric MSPs verify ECDSA P-256 signatures over SHA-256 of the message, DER
encoded, and reject the malleable high-S form: a signature ``(r, s)`` with
``s > n/2`` is replaced by ``(r, n - s)``, which verifies equally.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.utils import decode_dss_signature, encode_dss_signature
from fabric_protos.msp import identities_pb2

# Group orders of the curves Fabric's default (SW) BCCSP accepts.
_CURVE_ORDER = {
    "secp256r1": 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551,
    "secp384r1": 0xFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFFC7634D81F4372DDF581A0DB248B0A77AECEC196ACCC52973,
}


@dataclass(frozen=True)
class Identity:
    """An X.509 identity of an MSP: what the peer sees as the creator."""

    msp_id: str
    cert_pem: bytes

    def serialize(self) -> bytes:
        """``msp.SerializedIdentity`` bytes (the proposal's ``creator``)."""
        return identities_pb2.SerializedIdentity(mspid=self.msp_id, id_bytes=self.cert_pem).SerializeToString()

    @classmethod
    def from_files(cls, msp_id: str, cert_path: str | Path) -> "Identity":
        pem = Path(cert_path).expanduser().read_bytes()
        x509.load_pem_x509_certificate(pem)  # fail early, with a clear error, on a non-certificate
        return cls(msp_id=msp_id, cert_pem=pem)


class Signer:
    """ECDSA signer producing DER, low-S signatures over SHA-256(message)."""

    def __init__(self, private_key: ec.EllipticCurvePrivateKey):
        if not isinstance(private_key, ec.EllipticCurvePrivateKey):
            raise TypeError("Fabric identities use ECDSA keys")
        order = _CURVE_ORDER.get(private_key.curve.name)
        if order is None:
            raise ValueError(f"unsupported curve {private_key.curve.name} (Fabric accepts P-256 and P-384)")
        self._key = private_key
        self._order = order
        self._hash = hashes.SHA256() if private_key.curve.name == "secp256r1" else hashes.SHA384()

    @classmethod
    def from_pem(cls, pem: bytes) -> "Signer":
        return cls(serialization.load_pem_private_key(pem, password=None))

    @classmethod
    def from_file(cls, path: str | Path) -> "Signer":
        return cls.from_pem(Path(path).expanduser().read_bytes())

    def sign(self, message: bytes) -> bytes:
        der = self._key.sign(message, ec.ECDSA(self._hash))
        return to_low_s(der, self._order)

    def public_key(self) -> ec.EllipticCurvePublicKey:
        return self._key.public_key()


def to_low_s(der: bytes, order: int = _CURVE_ORDER["secp256r1"]) -> bytes:
    """Re-encode a DER ECDSA signature in low-S form (``s <= n/2``)."""
    r, s = decode_dss_signature(der)
    if s > order // 2:
        s = order - s
    return encode_dss_signature(r, s)


def is_low_s(der: bytes, order: int = _CURVE_ORDER["secp256r1"]) -> bool:
    _, s = decode_dss_signature(der)
    return s <= order // 2
