"""Helpers shared by the two contracts: canonical JSON, argument parsing, identity.

Everything here is deterministic and free of I/O so that every endorsing peer
computes identical bytes: canonical JSON has sorted keys, no insignificant
whitespace, ASCII only, and rejects NaN/Infinity both when writing and when
reading (Python's ``json`` accepts ``NaN`` tokens by default, which must never
reach the ledger).
"""

from __future__ import annotations

import hashlib
import json
import re
from functools import lru_cache
from typing import Any, Sequence

from cryptography import x509
from cryptography.x509.oid import NameOID

from uwbledger.ledger.api import ChaincodeStub, ContractError

#: Largest accepted single argument, bytes (a tick of 256 positions is ~25 KiB).
MAX_ARG_BYTES = 64 * 1024
#: Largest accepted sum of all argument sizes of one call, bytes.
MAX_TOTAL_BYTES = 128 * 1024
if MAX_ARG_BYTES > MAX_TOTAL_BYTES:  # pragma: no cover - check_args' fast path relies on it
    raise ImportError("MAX_ARG_BYTES must not exceed MAX_TOTAL_BYTES")
#: Largest integer accepted anywhere (keeps keys fixed-width and JSON exact).
MAX_INT = 10**15 - 1

_INT_RE = re.compile(rb"-?[0-9]{1,16}")
_MSP_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")

#: Every key the contracts write lies in [STATE_FIRST_KEY, STATE_END_KEY): printable ASCII
#: (an explicit end, since an empty end key means "open" on Fabric and "nothing" elsewhere).
STATE_FIRST_KEY = ""
STATE_END_KEY = "\x7f"

ROLE_ADMIN = "admin"
ROLE_CLIENT = "client"
ROLE_PEER = "peer"
ROLE_ORDERER = "orderer"


def json_str(text: Any) -> str:
    """``json.dumps(text)`` (ASCII output), without the encoder's overhead for plain strings."""
    if type(text) is str and text.isascii() and text.isprintable() and '"' not in text and "\\" not in text:
        return f'"{text}"'
    return json.dumps(text)


#: The canonical encoder, built once: ``json.dumps(obj, **options)`` builds a new
#: JSONEncoder on every call, which costs more than encoding a small record.
#: ``encode`` keeps no state between calls (safe from several threads).
_CANONICAL = json.JSONEncoder(sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def canonical_json(obj: Any) -> bytes:
    """Canonical JSON bytes: sorted keys, compact separators, ASCII, no NaN/inf."""
    try:
        return _CANONICAL.encode(obj).encode("ascii")
    except ValueError as exc:  # NaN/inf
        raise ContractError(f"value cannot be stored: {exc}") from exc


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name} is not allowed")


def _finite_float(text: str) -> float:
    value = float(text)
    if value != value or value in (float("inf"), float("-inf")):
        raise ValueError(f"non-finite number {text} is not allowed")
    return value


def check_args(function: str, args: Sequence[bytes], expected: int | tuple[int, int]) -> None:
    """Raise unless ``len(args)`` is ``expected`` (or within ``(lo, hi)``) and sizes are bounded."""
    if expected == 1 and len(args) == 1 and type(args[0]) is bytes and len(args[0]) <= MAX_ARG_BYTES:
        return  # the common case, all checks below hold (MAX_ARG_BYTES <= MAX_TOTAL_BYTES)
    lo, hi = (expected, expected) if isinstance(expected, int) else expected
    if not (lo <= len(args) <= hi):
        want = str(lo) if lo == hi else f"{lo} to {hi}"
        raise ContractError(f"{function}: expected {want} argument(s), got {len(args)}")
    total = 0
    for i, a in enumerate(args):
        if not isinstance(a, (bytes, bytearray)):
            raise ContractError(f"{function}: argument {i} must be bytes, got {type(a).__name__}")
        if len(a) > MAX_ARG_BYTES:
            raise ContractError(f"{function}: argument {i} is {len(a)} bytes, over the limit of {MAX_ARG_BYTES}")
        total += len(a)
    if total > MAX_TOTAL_BYTES:
        raise ContractError(f"{function}: arguments total {total} bytes, over the limit of {MAX_TOTAL_BYTES}")


def _no_dupes(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) == len(pairs):  # fast path: no key repeated (built in C)
        return out
    out = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k!r}")
        out[k] = v
    return out


#: One strict decoder, built once (``json.loads(text, **options)`` would build a
#: new JSONDecoder on every call); decoding keeps no state between calls.
_STRICT = json.JSONDecoder(parse_constant=_reject_constant, parse_float=_finite_float,
                           object_pairs_hook=_no_dupes)


def parse_json(function: str, what: str, raw: bytes) -> Any:
    """Parse one JSON argument strictly (UTF-8, no NaN/Infinity, no duplicate keys)."""
    raw = bytes(raw)
    # Fast path for canonical input (what the clients send): the C decoder without
    # hooks, accepted only if re-encoding gives back exactly the input bytes -- which
    # rules out repeated keys (they would be lost), NaN/Infinity (canonical_json
    # refuses them), non-ASCII and any other deviation. Everything else takes the
    # strict decoder below, with its errors. tests/ledger checks both agree.
    if raw[:1] in (b"{", b"["):
        try:
            obj = _PLAIN.decode(raw.decode("ascii"))
            if canonical_json(obj) == raw:
                return obj
        except (UnicodeDecodeError, ValueError, RecursionError, ContractError):
            pass
    return _parse_strict(function, what, raw)


_PLAIN = json.JSONDecoder()


def _parse_strict(function: str, what: str, raw: bytes) -> Any:
    try:
        text = raw.decode("utf-8")
        if text.startswith("\ufeff"):  # what json.loads says for a str with a BOM
            raise json.JSONDecodeError("Unexpected UTF-8 BOM (decode using utf-8-sig)", text, 0)
        return _STRICT.decode(text)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ContractError(f"{function}: {what} is not valid JSON: {exc}") from None


def parse_int_arg(function: str, what: str, raw: bytes, lo: int = 0, hi: int = MAX_INT) -> int:
    """Parse a decimal integer argument (ASCII digits, optional minus) within ``[lo, hi]``."""
    if not _INT_RE.fullmatch(bytes(raw)):
        shown = bytes(raw[:40]).decode("utf-8", "replace")
        raise ContractError(f"{function}: {what} must be a decimal integer, got {shown!r}")
    return check_int(function, what, int(raw), lo, hi)


def check_int(function: str, what: str, value: Any, lo: int = 0, hi: int = MAX_INT) -> int:
    """``value`` must be a JSON integer (not a bool, not a float) within ``[lo, hi]``."""
    if type(value) is int and lo <= value <= hi:  # fast path
        return value
    if isinstance(value, bool) or not isinstance(value, int):
        raise ContractError(f"{function}: {what} must be an integer, got {value!r}")
    if not (lo <= value <= hi):
        raise ContractError(f"{function}: {what} = {value} is outside [{lo}, {hi}]")
    return value


def check_number(function: str, what: str, value: Any, lo: float, hi: float) -> float:
    """``value`` must be a finite JSON number within ``[lo, hi]``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ContractError(f"{function}: {what} must be a number, got {value!r}")
    v = float(value)
    if not (lo <= v <= hi):  # also false for NaN
        raise ContractError(f"{function}: {what} = {value!r} is outside [{lo}, {hi}]")
    return v


def check_msp_id(function: str, what: str, value: Any) -> str:
    if not isinstance(value, str) or not _MSP_RE.fullmatch(value):
        raise ContractError(f"{function}: {what} must be an MSP id like 'Org1MSP', got {value!r}")
    return value


def check_keys(function: str, what: str, obj: Any, required: set[str], optional: set[str] = frozenset()) -> dict:
    if not isinstance(obj, dict):
        raise ContractError(f"{function}: {what} must be a JSON object, got {type(obj).__name__}")
    missing = required - obj.keys()
    if missing:
        raise ContractError(f"{function}: {what} is missing field(s) {sorted(missing)}")
    extra = obj.keys() - required - optional
    if extra:
        raise ContractError(f"{function}: {what} has unknown field(s) {sorted(extra)}")
    return obj


@lru_cache(maxsize=1024)
def cert_role_and_name(cert_pem: bytes) -> tuple[str, str]:
    """(NodeOU role, common name) of a PEM certificate, as a Fabric MSP with NodeOUs reads it.

    The role is the ``OU`` attribute of the subject that is one of ``admin``,
    ``client``, ``peer``, ``orderer`` (Fabric's NodeOU identifiers).
    """
    try:
        cert = x509.load_pem_x509_certificate(cert_pem)
    except ValueError as exc:
        raise ContractError(f"creator certificate cannot be parsed: {exc}") from None
    ous = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)]
    roles = [ou for ou in ous if ou in (ROLE_ADMIN, ROLE_CLIENT, ROLE_PEER, ROLE_ORDERER)]
    cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    cn = str(cns[0].value) if cns else ""
    return (str(roles[0]) if len(roles) == 1 else ""), cn


def require_role(stub: ChaincodeStub, function: str, allowed: tuple[str, ...]) -> str:
    """Check the creator's NodeOU is one of ``allowed``; return the creator's MSP id."""
    creator = stub.get_creator()
    role, cn = cert_role_and_name(bytes(creator.cert_pem))
    if role not in allowed:
        raise ContractError(
            f"{function}: access denied for {creator.msp_id}/{cn or '?'}: role {role or 'none'!r}, "
            f"requires {' or '.join(allowed)}")
    return creator.msp_id


class ContractBase:
    """Dispatch ``invoke(stub, function, args)`` to the subclass's ``_fn_<function>`` method.

    Unknown names (and names that are not identifiers) are rejected with a
    :class:`ContractError` naming the contract and the function.
    """

    name: str

    def invoke(self, stub: ChaincodeStub, function: str, args: Sequence[bytes]) -> bytes:
        handler = getattr(self, f"_fn_{function}", None) if function.isidentifier() else None
        if handler is None:
            raise ContractError(f"{self.name}: unknown function {function!r}")
        return handler(stub, function, args)

    def _fn_StateDigest(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        """Read-only: ``{"keys": n, "sha256": hex}`` over every key and value of this contract's
        state, in key order, so two peers' states can be compared (evaluated on each peer)."""
        check_args(fn, args, 0)
        h = hashlib.sha256()
        n = 0
        for key, value in stub.get_state_by_range(STATE_FIRST_KEY, STATE_END_KEY):
            k = key.encode("utf-8")
            h.update(b"%d:%s%d:%s" % (len(k), k, len(value), value))
            n += 1
        return canonical_json({"keys": n, "sha256": h.hexdigest()})
