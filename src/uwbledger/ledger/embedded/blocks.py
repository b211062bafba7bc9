"""Block and transaction formats of the embedded ledger, and transaction validation.

Shaped after Fabric, in canonical JSON instead of protobuf:

- **Proposal** (signed by the client): ``{"channel", "chaincode", "function",
  "args": [base64], "tx_id", "nonce", "timestamp": [s, ns], "creator":
  {"msp_id", "cert_pem"}}``. ``tx_id = sha256(nonce || msp_id || cert_pem)``.
- **Response** (signed by each endorsing peer): ``{"proposal_hash",
  "chaincode", "status", "payload", "rwset"}``; every endorser must produce the
  identical bytes.
- **Envelope**: ``{"type": "tx", "proposal", "signature", "response",
  "endorsements": [{"msp_id", "peer", "signature", "batch": {"index", "size",
  "path"}}]}``. Fabric additionally has the client sign the whole envelope;
  here the endorsements already bind the response to the signed proposal, so
  that second client signature is omitted.
- **Endorsement signature** (batch signing): a peer endorses a batch of
  transactions (one tick's records, or a single transaction: a batch of one)
  and signs once, over :func:`batch_message` = canonical JSON of ``{"type":
  "endorsement-batch", "channel", "size", "root"}``. ``root`` is the root of a
  binary Merkle tree whose leaves are ``SHA-256(0x00 || response bytes)`` of
  the transactions it endorsed in that batch, in batch order; inner nodes are
  ``SHA-256(0x01 || left || right)``, an odd last node is promoted to the next
  level unchanged (prefixes as in RFC 6962, so a leaf can never pass for an
  inner node). Each transaction's endorsement carries its leaf ``index``, the
  batch ``size`` and the sibling hashes ``path`` (base64) from its leaf to the
  root, so every transaction is verifiable from its own bytes. An endorsement
  without ``batch`` (written before batch signing) is a signature over the
  response bytes themselves; both verify.
- **Block**: header ``{"number", "previous_hash", "data_hash"}`` (its SHA-256 is
  the block hash, chained into the next header); data = the envelopes, each
  prefixed by its 4-byte big-endian length (``data_hash`` = SHA-256 of it);
  metadata ``{"validation": [code per tx]}``. Block 0 holds the channel config
  (organisations, CA and peer certificates, endorsement policy).
"""

from __future__ import annotations

import base64
import datetime as _dt
import hashlib
import json
from dataclasses import dataclass
from json.encoder import encode_basestring_ascii as _esc  # the C escaper of json.dumps(ensure_ascii=True)
from typing import Any, Callable, Iterator, Sequence

from uwbledger.ledger.contracts._common import canonical_json
from uwbledger.ledger.embedded.stub import RWSet, StateView, Version, mvcc_conflict
from uwbledger.ledger.identity import IdentityError, cert_role, verify_issued_by, verify_signature

ZERO_HASH = "0" * 64

VALID = "VALID"
MVCC_READ_CONFLICT = "MVCC_READ_CONFLICT"
PHANTOM_READ_CONFLICT = "PHANTOM_READ_CONFLICT"
ENDORSEMENT_POLICY_FAILURE = "ENDORSEMENT_POLICY_FAILURE"
DUPLICATE_TXID = "DUPLICATE_TXID"
BAD_PROPOSAL = "BAD_PROPOSAL"
BAD_RESPONSE = "BAD_RESPONSE"


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def unb64(text: str) -> bytes:
    return base64.b64decode(text, validate=True)


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def tx_id_for(nonce: bytes, msp_id: str, cert_pem: bytes) -> str:
    return hashlib.sha256(nonce + msp_id.encode() + cert_pem).hexdigest()


# -- channel configuration ------------------------------------------------------

@dataclass(frozen=True)
class OrgConfig:
    name: str
    msp_id: str
    ca_pem: bytes
    peer_label: str
    peer_cert_pem: bytes


@dataclass(frozen=True)
class ChannelConfig:
    channel: str
    orgs: tuple[OrgConfig, ...]
    policy: str  #: ``majority`` (more than half), ``all``, ``any`` or an integer N
    chaincodes: tuple[str, ...]
    max_batch: int = 64
    scenario: str = ""

    def required_endorsements(self) -> int:
        return required_endorsements(self.policy, len(self.orgs))

    def org_by_msp(self, msp_id: str) -> OrgConfig | None:
        for o in self.orgs:
            if o.msp_id == msp_id:
                return o
        return None

    def to_json(self) -> dict[str, Any]:
        return {
            "type": "config", "channel": self.channel, "policy": self.policy,
            "chaincodes": list(self.chaincodes), "max_batch": self.max_batch, "scenario": self.scenario,
            "orgs": [{"name": o.name, "msp_id": o.msp_id, "ca_pem": o.ca_pem.decode(),
                      "peer": o.peer_label, "peer_cert_pem": o.peer_cert_pem.decode()} for o in self.orgs],
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> "ChannelConfig":
        if obj.get("type") != "config":
            raise ValueError("block 0 does not hold a channel configuration")
        return cls(
            channel=obj["channel"], policy=obj["policy"], chaincodes=tuple(obj["chaincodes"]),
            max_batch=int(obj["max_batch"]), scenario=obj.get("scenario", ""),
            orgs=tuple(OrgConfig(o["name"], o["msp_id"], o["ca_pem"].encode(), o["peer"],
                                 o["peer_cert_pem"].encode()) for o in obj["orgs"]),
        )


def required_endorsements(policy: str, n_orgs: int) -> int:
    """Number of distinct organisations whose peers must endorse."""
    if policy == "majority":
        return n_orgs // 2 + 1
    if policy == "all":
        return n_orgs
    if policy == "any":
        return 1
    try:
        n = int(policy)
    except ValueError:
        raise ValueError(f"endorsement policy must be majority, all, any or an integer, got {policy!r}") from None
    if not 1 <= n <= n_orgs:
        raise ValueError(f"endorsement policy {n} must be between 1 and the {n_orgs} organisations")
    return n


# -- blocks -----------------------------------------------------------------------

def pack_data(envelopes: Sequence[bytes]) -> bytes:
    return b"".join(len(e).to_bytes(4, "big") + e for e in envelopes)


def unpack_data(data: bytes) -> list[bytes]:
    out, i = [], 0
    while i < len(data):
        if i + 4 > len(data):
            raise ValueError("truncated block data")
        n = int.from_bytes(data[i:i + 4], "big")
        if i + 4 + n > len(data):
            raise ValueError("truncated envelope in block data")
        out.append(data[i + 4:i + 4 + n])
        i += 4 + n
    return out


def make_header(number: int, previous_hash: str, data: bytes) -> bytes:
    return canonical_json({"number": number, "previous_hash": previous_hash, "data_hash": sha256_hex(data)})


def block_hash(header: bytes) -> str:
    return sha256_hex(header)


def make_metadata(codes: Sequence[str]) -> bytes:
    return canonical_json({"validation": list(codes)})


# -- transactions -----------------------------------------------------------------

@dataclass
class TxParts:
    """A transaction's pieces, parsed once."""

    tx_id: str
    proposal_bytes: bytes
    signature: bytes
    proposal: dict[str, Any]
    response_bytes: bytes
    response: dict[str, Any]
    endorsements: list[dict[str, Any]]
    rwset: RWSet

    @property
    def timestamp(self) -> tuple[int, int]:
        s, ns = self.proposal["timestamp"]
        return int(s), int(ns)

    @property
    def creator(self) -> tuple[str, bytes]:
        c = self.proposal["creator"]
        return c["msp_id"], c["cert_pem"].encode()

    def envelope(self) -> bytes:
        """The canonical JSON bytes of the envelope (equal to ``canonical_json`` of its dict)."""
        return envelope_bytes(self.proposal_bytes, self.signature, self.response_bytes, self.endorsements)


# -- canonical JSON of the hot-path objects, formatted directly ---------------------
#
# Equal byte for byte to canonical_json (sorted keys, compact separators, ASCII)
# -- tests/ledger/test_batch.py checks it on random inputs -- but without the
# generic encoder's per-dict sorting and type dispatch, which costs more than the
# strings themselves (about 35 us per envelope and per proposal). Strings go
# through the same C escaper that json.dumps(ensure_ascii=True) uses; anything
# not of the exact expected shape falls back to canonical_json.

def _int(v: Any) -> bool:
    return type(v) is int


def endorsement_json(msp_id: str, peer: str, signature: str, index: int, size: int, path: Sequence[str]) -> str:
    """``canonical_json`` (as str) of a batch endorsement ``{"msp_id", "peer", "signature", "batch"}``."""
    return (f'{{"batch":{{"index":{index},"path":[{",".join(map(_esc, path))}],"size":{size}}},'
            f'"msp_id":{_esc(msp_id)},"peer":{_esc(peer)},"signature":{_esc(signature)}}}')


def _endorsement_json(e: Any) -> str:
    if type(e) is dict and len(e) == 4 and "batch" in e:
        b, msp, peer, sig = e["batch"], e.get("msp_id"), e.get("peer"), e.get("signature")
        if (type(b) is dict and len(b) == 3 and _int(b.get("index")) and _int(b.get("size"))
                and type(b.get("path")) is list and all(type(x) is str for x in b["path"])
                and type(msp) is str and type(peer) is str and type(sig) is str):
            return endorsement_json(msp, peer, sig, b["index"], b["size"], b["path"])
    return canonical_json(e).decode("ascii")


def envelope_bytes(proposal: bytes, signature: bytes, response: bytes, endorsements: Sequence[Any],
                   endorsements_json: Sequence[str] | None = None) -> bytes:
    """``canonical_json({"type": "tx", "proposal", "signature", "response", "endorsements"})``.

    ``endorsements_json``: the endorsements already formatted (:func:`endorsement_json`).
    """
    ends = endorsements_json if endorsements_json is not None else list(map(_endorsement_json, endorsements))
    return (f'{{"endorsements":[{",".join(ends)}],'
            f'"proposal":{_esc(proposal.decode())},"response":{_esc(response.decode())},'
            f'"signature":"{b64(signature)}","type":"tx"}}').encode("ascii")


def creator_json(msp_id: str, cert_pem: bytes) -> str:
    """The ``creator`` member of a proposal (cacheable per identity)."""
    return f'{{"cert_pem":{_esc(cert_pem.decode())},"msp_id":{_esc(msp_id)}}}'


def proposal_bytes(channel: str, chaincode: str, function: str, args_b64: Sequence[str], tx_id: str,
                   nonce_b64: str, timestamp: tuple[int, int], creator: str) -> bytes:
    """``canonical_json`` of a proposal; ``creator`` is :func:`creator_json` of the submitter."""
    s, ns = timestamp
    if not (_int(s) and _int(ns)):
        raise TypeError("proposal timestamp must be two integers")
    return (f'{{"args":[{",".join(map(_esc, args_b64))}],"chaincode":{_esc(chaincode)},"channel":{_esc(channel)},'
            f'"creator":{creator},"function":{_esc(function)},"nonce":{_esc(nonce_b64)},'
            f'"timestamp":[{s},{ns}],"tx_id":{_esc(tx_id)}}}').encode("ascii")


def parse_envelope(env: bytes) -> TxParts:
    """Parse an envelope (raises ValueError/KeyError on malformed bytes)."""
    obj = json.loads(env)
    if obj.get("type") != "tx":
        raise ValueError("envelope is not a transaction")
    pb = obj["proposal"].encode()
    rb = obj["response"].encode()
    proposal = json.loads(pb)
    response = json.loads(rb)
    ends = obj["endorsements"]
    if not isinstance(ends, list) or not all(isinstance(e, dict) for e in ends):
        raise ValueError("endorsements must be a list of objects")
    return TxParts(proposal["tx_id"], pb, unb64(obj["signature"]), proposal, rb, response,
                   list(ends), RWSet.from_json(response["rwset"]))


def check_creator(config: ChannelConfig, msp_id: str, cert_pem: bytes, at: _dt.datetime | None = None) -> str:
    """MSP check of a submitter: known org, certificate issued by that org's CA, role admin/client.

    Returns the NodeOU role; raises IdentityError naming the problem.
    """
    org = config.org_by_msp(msp_id)
    if org is None:
        raise IdentityError(f"unknown organisation MSP id {msp_id!r}")
    verify_issued_by(cert_pem, org.ca_pem, at)
    role = cert_role(cert_pem)
    if role not in ("admin", "client"):
        raise IdentityError(f"identity of {msp_id} has role {role!r}; only admin or client may submit")
    return role


# -- batch endorsement (one peer signature over a Merkle root) --------------------
#
# Written here rather than taken from a library: the tree is a dozen lines of
# hashlib, and the Merkle packages on PyPI either lack RFC 6962-style domain
# separation or fix a different tree shape/encoding than the one the envelope
# needs to spell out.

def merkle_leaf(response_bytes: bytes) -> bytes:
    """Leaf hash of one endorsed response (domain-separated from inner nodes)."""
    return hashlib.sha256(b"\x00" + response_bytes).digest()


def _merkle_node(left: bytes, right: bytes) -> bytes:
    return hashlib.sha256(b"\x01" + left + right).digest()


def merkle_tree(leaves: Sequence[bytes]) -> tuple[bytes, list[list[bytes]]]:
    """(root, audit path of every leaf) of the batch tree; an odd last node is promoted unchanged."""
    if not leaves:
        raise ValueError("a Merkle tree needs at least one leaf")
    paths: list[list[bytes]] = [[] for _ in leaves]
    pos = list(range(len(leaves)))
    level = list(leaves)
    while len(level) > 1:
        for i, p in enumerate(pos):
            if p ^ 1 < len(level):
                paths[i].append(level[p ^ 1])
            pos[i] = p >> 1
        level = [_merkle_node(level[j], level[j + 1]) if j + 1 < len(level) else level[j]
                 for j in range(0, len(level), 2)]
    return level[0], paths


def merkle_root_from_path(leaf: bytes, index: int, size: int, path: Sequence[bytes]) -> bytes | None:
    """The root that ``leaf`` at ``index`` of a ``size``-leaf tree with sibling ``path`` proves,
    or None if the path has the wrong length for that position."""
    h, i, m, k = leaf, index, size, 0
    while m > 1:
        if i ^ 1 < m:
            if k >= len(path):
                return None
            h = _merkle_node(path[k], h) if i & 1 else _merkle_node(h, path[k])
            k += 1
        i >>= 1
        m = (m + 1) >> 1
    return h if k == len(path) else None


def batch_message(channel: str, size: int, root: bytes) -> bytes:
    """The bytes an endorsing peer signs for a batch: channel, number of leaves and Merkle root."""
    return canonical_json({"type": "endorsement-batch", "channel": channel, "size": size, "root": b64(root)})


def endorsement_message(config: ChannelConfig, e: dict[str, Any], response_bytes: bytes) -> bytes | str:
    """What endorsement ``e`` of a transaction with ``response_bytes`` must be a signature of,
    or a problem description if its batch proof is malformed."""
    batch = e.get("batch")
    if batch is None:
        return response_bytes  # single-transaction endorsement (format before batch signing)
    if not isinstance(batch, dict) or set(batch) != {"index", "size", "path"}:
        return "endorsement batch proof must have exactly index, size and path"
    index, size, path = batch["index"], batch["size"], batch["path"]
    if type(index) is not int or type(size) is not int or not 0 <= index < size or not isinstance(path, list):
        return f"endorsement batch proof has a bad index {index!r} / size {size!r}"
    try:
        sibs = [unb64(x) for x in path]
    except (TypeError, ValueError):
        return "endorsement batch path is not base64"
    if any(len(x) != 32 for x in sibs):
        return "endorsement batch path holds a hash that is not 32 bytes"
    root = merkle_root_from_path(merkle_leaf(response_bytes), index, size, sibs)
    if root is None:
        return f"endorsement batch path has {len(sibs)} hashes, wrong for leaf {index} of {size}"
    return batch_message(config.channel, size, root)


def check_signatures(config: ChannelConfig, parts: TxParts,
                     creators_ok: set[tuple[str, bytes]] | None = None,
                     verified: set[tuple[bytes, bytes, bytes]] | None = None) -> str | None:
    """Cryptographic checks of a transaction; returns a problem description or None.

    ``creators_ok`` memoises creator certificates already chain-checked in this
    run (the certificate check is a pure function of the cert and the CA).
    ``verified`` memoises (certificate, signature, message) triples that
    verified in this run: a peer's batch signature is shared by the
    transactions of its batch, and ECDSA verification is a pure function of
    those three, so it is computed once; each transaction's own Merkle path is
    still checked against the signed root.
    """
    msp_id, cert_pem = parts.creator
    if creators_ok is None or (msp_id, cert_pem) not in creators_ok:
        try:
            check_creator(config, msp_id, cert_pem)
        except IdentityError as exc:
            return f"creator: {exc}"
        if creators_ok is not None:
            creators_ok.add((msp_id, cert_pem))
    if not verify_signature(cert_pem, parts.signature, parts.proposal_bytes):
        return "client signature of the proposal does not verify"
    for e in parts.endorsements:
        org = config.org_by_msp(e.get("msp_id", ""))
        if org is None:
            return f"endorsement by unknown organisation {e.get('msp_id')!r}"
        msg = endorsement_message(config, e, parts.response_bytes)
        if isinstance(msg, str):
            return f"endorsement of {org.msp_id}: {msg}"
        try:
            sig = unb64(e["signature"])
        except (KeyError, TypeError, ValueError):
            return f"endorsement signature of {org.msp_id} is missing or not base64"
        memo = (org.peer_cert_pem, sig, msg)
        if verified is not None and memo in verified:
            continue
        if not verify_signature(org.peer_cert_pem, sig, msg):
            return f"endorsement signature of {org.msp_id} does not verify"
        if verified is not None:
            verified.add(memo)
    return None


def check_structure(config: ChannelConfig, parts: TxParts) -> tuple[str, str] | None:
    """Non-cryptographic checks (consistency and endorsement policy); (code, why) or None."""
    p, r = parts.proposal, parts.response
    try:
        nonce = unb64(p["nonce"])
    except (KeyError, ValueError):
        return BAD_PROPOSAL, "proposal nonce missing or not base64"
    msp_id, cert_pem = parts.creator
    if p.get("channel") != config.channel:
        return BAD_PROPOSAL, f"proposal is for channel {p.get('channel')!r}"
    if p.get("chaincode") not in config.chaincodes:
        return BAD_PROPOSAL, f"unknown chaincode {p.get('chaincode')!r}"
    if tx_id_for(nonce, msp_id, cert_pem) != parts.tx_id:
        return BAD_PROPOSAL, "tx id is not sha256(nonce, creator)"
    if r.get("proposal_hash") != sha256_hex(parts.proposal_bytes) or r.get("chaincode") != p.get("chaincode") \
            or r.get("status") != 200:
        return BAD_RESPONSE, "response does not belong to the proposal or is not a success"
    msps = {e.get("msp_id") for e in parts.endorsements}
    if len(msps) != len(parts.endorsements) or not all(config.org_by_msp(str(m)) for m in msps):
        return ENDORSEMENT_POLICY_FAILURE, "duplicate or unknown endorsing organisation"
    if len(msps) < config.required_endorsements():
        return ENDORSEMENT_POLICY_FAILURE, (f"{len(msps)} endorsements, policy {config.policy!r} requires "
                                            f"{config.required_endorsements()}")
    return None


class Overlay:
    """A state view plus the writes of the block's earlier valid transactions."""

    def __init__(self, base: StateView) -> None:
        self.base = base
        self.upd: dict[tuple[str, str], tuple[bytes, Version]] = {}

    def get(self, ns: str, key: str) -> tuple[bytes, Version] | None:
        hit = self.upd.get((ns, key))
        return hit if hit is not None else self.base.get(ns, key)

    def range(self, ns: str, start: str, end: str) -> Iterator[tuple[str, bytes, Version]]:
        merged = {k: (v, ver) for k, v, ver in self.base.range(ns, start, end)}
        for (n, k), (v, ver) in self.upd.items():
            if n == ns and start <= k < end:
                merged[k] = (v, ver)
        return iter([(k, merged[k][0], merged[k][1]) for k in sorted(merged)])

    def history(self, ns: str, key: str):  # pragma: no cover - not used during validation
        return self.base.history(ns, key)

    def apply(self, rwset: RWSet, version: Version) -> None:
        for key, value in rwset.writes.items():
            self.upd[key] = (value, version)


def validate_tx(config: ChannelConfig, parts: TxParts, overlay: Overlay, seen_tx: set[str],
                committed_tx: Callable[[str], bool], signatures: bool,
                creators_ok: set[tuple[str, bytes]] | None = None,
                verified: set[tuple[bytes, bytes, bytes]] | None = None) -> tuple[str, str]:
    """Validation code of one ordered transaction (and why), like Fabric's committer."""
    if parts.tx_id in seen_tx or committed_tx(parts.tx_id):
        return DUPLICATE_TXID, f"tx id {parts.tx_id} already ordered"
    bad = check_structure(config, parts)
    if bad is not None:
        return bad
    if signatures:
        why = check_signatures(config, parts, creators_ok, verified)
        if why is not None:
            return (BAD_PROPOSAL if why.startswith(("creator", "client")) else ENDORSEMENT_POLICY_FAILURE), why
    conflict = mvcc_conflict(overlay, parts.rwset)
    if conflict is not None:
        return (PHANTOM_READ_CONFLICT if conflict.startswith("range") else MVCC_READ_CONFLICT), conflict
    return VALID, ""
