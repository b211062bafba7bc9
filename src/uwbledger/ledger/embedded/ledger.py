"""The embedded permissioned ledger: organisations' peers, an orderer and a committer in one process.

Transaction flow (as in Fabric, with all parties in one process):

1. The client (a :class:`~uwbledger.ledger.identity.Identity`) builds a
   proposal and signs it (ECDSA P-256).
2. The proposal is checked once for all in-process peers (they share one MSP):
   the creator's organisation is on the channel, its certificate is issued by
   that organisation's CA, its NodeOU is admin or client, the signature and the
   tx id are valid and the tx id is new.
3. One peer per organisation, as many organisations as the endorsement policy
   requires (default: a majority), each **executes the chaincode
   independently** against the committed state and signs its response
   (result + read-write set). All responses must be byte-identical.
4. The endorsed transaction is queued at the orderer. A block is cut when the
   batch is full (``max_batch``) or when a client waits for a commit status
   (the batch timeout of a synchronous client), so one block -- one fsync --
   carries all transactions in flight, e.g. one tick's records.
5. The committer validates each transaction in block order (duplicate tx id,
   endorsement policy, MVCC read versions including phantom reads; with
   ``verify_signatures_at_commit`` also every signature again), then writes the
   block, the valid write sets, the key history and the tx index in one SQLite
   transaction. ``get_status`` returns only after that transaction is durable.

Signatures are verified again at commit for every transaction that this
process did not produce: one handed to :meth:`EmbeddedLedger.submit` that was
not endorsed here, or whose proposal, client signature, response or
endorsements differ from what :meth:`EmbeddedLedger.endorse` returned (such a
transaction is committed as its envelope bytes say, re-parsed). A transaction
endorsed here and submitted unchanged is not re-verified: its client signature
was verified at endorsement and its endorsements were produced moments earlier
by this process with keys it holds, so re-verifying would only re-check our own
work (Fabric's committer needs it because endorsements come from other
machines). ``verify_signatures_at_commit=True`` re-verifies everything.
``uwbledger ledger verify`` re-verifies every client and endorsement signature
from the stored bytes.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import os
import threading
import time
from pathlib import Path
from typing import Any, Sequence

from uwbledger.ledger.api import (
    CHANNEL,
    PATH_TRACKING,
    ROLE_ALLOCATION,
    CommitError,
    CommitStatusError,
    ContractError,
    Creator,
    EndorseError,
    EvaluateError,
    GatewayError,
    Status,
    SubmitError,
)
from uwbledger.ledger.contracts import all_contracts, canonical_json
from uwbledger.ledger.embedded import blocks as B
from uwbledger.ledger.embedded.stub import simulate
from uwbledger.ledger.embedded.store import DB_NAME, Store
from uwbledger.ledger.identity import (
    Identity,
    IdentityError,
    create_ca,
    issue_identity,
    load_identity,
    save_ca,
    save_identity,
    validity_of,
    verify_signature,
)

CRYPTO_DIR = "crypto"
LOCK_NAME = "LOCK"
USERS = (("admin", "admin"), ("client", "client"), ("peer0", "peer"))


class LedgerError(Exception):
    """The ledger directory cannot be created or opened; the message says why."""


class EmbeddedLedger:
    """An open embedded ledger (one process holds it, guarded by a lock file)."""

    backend = "embedded"

    def __init__(self, path: str | os.PathLike[str], *, verify_signatures_at_commit: bool = False,
                 max_batch: int | None = None, execution: str = "each") -> None:
        """Open the ledger at ``path``.

        ``execution``: ``"each"`` (default) -- every endorsing peer executes the
        chaincode itself, as in Fabric; ``"once"`` -- one execution whose
        response every endorsing peer signs (all in-process peers read the same
        state database, so repeated execution can only expose a
        non-deterministic contract; it is an explicit speed option, not a
        default).
        """
        if execution not in ("each", "once"):
            raise ValueError(f"execution must be 'each' or 'once', got {execution!r}")
        self.execution = execution
        self._closed = True
        self.path = Path(path)
        db = self.path / DB_NAME
        if not db.exists():
            raise LedgerError(f"{self.path}: no embedded ledger here (run 'uwbledger ledger init {self.path}')")
        self._lockfile = open(self.path / LOCK_NAME, "a+")
        try:
            fcntl.flock(self._lockfile, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lockfile.close()
            raise LedgerError(f"{self.path}: the ledger is open in another process") from None
        try:
            self._open(db, verify_signatures_at_commit, max_batch)
        except BaseException:
            if hasattr(self, "store"):
                self.store.close()
            fcntl.flock(self._lockfile, fcntl.LOCK_UN)
            self._lockfile.close()
            raise
        self._closed = False

    def _open(self, db: Path, verify_signatures_at_commit: bool, max_batch: int | None) -> None:
        self.store = Store(db)
        genesis = self.store.block(0)
        if genesis is None:
            raise LedgerError(f"{db}: the database has no genesis block")
        header, data, _ = genesis
        self.config = B.ChannelConfig.from_json(json.loads(B.unpack_data(data)[0]))
        self.max_batch = int(max_batch or self.config.max_batch)
        self.verify_signatures_at_commit = verify_signatures_at_commit
        self.contracts = all_contracts()
        self._height = self.store.height()
        self.store.sync()  # blocks a crashed process committed without fsync become durable now
        self._durable_height = self._height
        last = self.store.block(self._height - 1)
        assert last is not None
        self._last_hash = B.block_hash(last[0])
        self._lock = threading.RLock()
        self._queue: list[tuple[B.TxParts, bytes, bool]] = []  # (tx, envelope, produced here)
        self._queued_ids: set[str] = set()
        #: tx ids endorse() found in no block (nor queued) and not committed since: only this
        #: process writes the database (lock file) and every commit removes its ids from here,
        #: so for these the tx index need not be asked again at submit and at commit
        self._fresh_ids: set[str] = set()
        #: what endorse() produced, by tx id: (proposal, client signature, response, endorsements);
        #: a submitted transaction that differs from it (or was not endorsed here) has all its
        #: signatures verified again at commit
        self._produced: dict[str, tuple[bytes, bytes, bytes, list[dict[str, str]]]] = {}
        self._status: dict[str, Status] = {}
        self._identities: dict[str, Identity] = {}
        self._peers: dict[str, Identity] = {}
        #: creator certificates that passed the MSP check -> their validity window
        self._known_certs: dict[tuple[str, bytes], tuple[_dt.datetime, _dt.datetime]] = {}
        self._creators_ok: set[tuple[str, bytes]] = set()
        self._endorser_sets: dict[str, list[B.OrgConfig]] = {}  # config is fixed while open  # chain-checked at commit (validate_tx memo)
        for org in self.config.orgs:
            peer = self.identity(org.peer_label)
            if peer.cert_pem != org.peer_cert_pem:
                raise LedgerError(f"{org.peer_label}: certificate on disk differs from the channel config")
            self._peers[org.msp_id] = peer

    # -- identities -------------------------------------------------------
    @property
    def identities(self) -> tuple[str, ...]:
        """Labels (``Org1/admin``...) of every identity stored under the ledger directory."""
        root = self.path / CRYPTO_DIR
        return tuple(sorted(f"{o.name}/{u.name}" for o in self.config.orgs
                            for u in (root / o.name / "users").iterdir() if (u / "cert.pem").exists()))

    def identity(self, label: str) -> Identity:
        ident = self._identities.get(label)
        if ident is None:
            org = label.split("/", 1)[0]
            cfg = next((o for o in self.config.orgs if o.name == org), None)
            if cfg is None:
                raise IdentityError(f"identity {label!r}: no organisation {org!r} on channel {self.config.channel} "
                                    f"(organisations: {[o.name for o in self.config.orgs]})")
            ident = load_identity(self.path / CRYPTO_DIR, label, cfg.msp_id)
            self._identities[label] = ident
        return ident

    def gateway(self, identity: str | Identity) -> "EmbeddedGateway":
        ident = identity if isinstance(identity, Identity) else self.identity(identity)
        return EmbeddedGateway(self, ident)

    # -- proposals ----------------------------------------------------------
    def _proposal(self, ident: Identity, chaincode: str, function: str, args: Sequence[bytes],
                  timestamp: tuple[int, int] | None) -> tuple[bytes, bytes, dict[str, Any]]:
        nonce = os.urandom(24)
        if timestamp is None:
            now = time.time_ns()
            timestamp = (now // 1_000_000_000, now % 1_000_000_000)
        prop = {
            "channel": self.config.channel, "chaincode": chaincode, "function": function,
            "args": [B.b64(a) for a in args], "tx_id": B.tx_id_for(nonce, ident.msp_id, ident.cert_pem),
            "nonce": B.b64(nonce), "timestamp": list(timestamp),
            "creator": {"msp_id": ident.msp_id, "cert_pem": ident.cert_pem.decode()},
        }
        pb = canonical_json(prop)
        return pb, ident.sign(pb), prop

    def _check_proposal(self, pb: bytes, sig: bytes, prop: dict[str, Any], err: type[GatewayError]) -> Creator:
        """The in-process peers' shared MSP check of a signed proposal."""
        tx_id = prop["tx_id"]
        msp_id, cert = prop["creator"]["msp_id"], prop["creator"]["cert_pem"].encode()
        key = (msp_id, cert)
        now = _dt.datetime.now(_dt.timezone.utc)
        window = self._known_certs.get(key)
        if window is None:
            # Chain (issued by the org's CA), NodeOU role and validity, checked once per
            # certificate: the result is a pure function of (msp id, cert, channel CAs)
            # except for the validity period, which is re-checked below on every use.
            try:
                B.check_creator(self.config, msp_id, cert, now)
                window = self._known_certs[key] = validity_of(cert)
            except IdentityError as exc:
                raise err(f"access denied: {exc}", transaction_id=tx_id) from None
        elif not window[0] <= now <= window[1]:
            raise err(f"access denied: creator certificate of {msp_id} is not valid at {now.isoformat()}",
                      transaction_id=tx_id)
        if not verify_signature(cert, sig, pb):
            raise err("access denied: proposal signature does not verify", transaction_id=tx_id)
        if prop["channel"] != self.config.channel:
            raise err(f"channel {prop['channel']!r} does not exist", transaction_id=tx_id)
        if prop["chaincode"] not in self.contracts:
            raise err(f"chaincode {prop['chaincode']!r} is not deployed on {self.config.channel}",
                      transaction_id=tx_id)
        return Creator(msp_id, cert)

    def _endorsers(self, creator_msp: str) -> list[B.OrgConfig]:
        """The creator's own organisation first, then the others in channel order, as many as the policy needs."""
        hit = self._endorser_sets.get(creator_msp)
        if hit is None:
            need = self.config.required_endorsements()
            orgs = list(self.config.orgs)
            own = [o for o in orgs if o.msp_id == creator_msp]
            hit = self._endorser_sets[creator_msp] = (own + [o for o in orgs if o.msp_id != creator_msp])[:need]
        return hit

    def evaluate(self, ident: Identity, chaincode: str, function: str, args: Sequence[bytes]) -> bytes:
        """Query: execute on one peer of the caller's organisation, commit nothing."""
        with self._lock:
            self._check_open()
            pb, sig, prop = self._proposal(ident, chaincode, function, args, None)
            creator = self._check_proposal(pb, sig, prop, EvaluateError)
            try:
                result, _ = simulate(self.store, self.contracts, chaincode, function, args, creator,
                                     prop["tx_id"], tuple(prop["timestamp"]), self.config.channel)
            except ContractError as exc:
                raise EvaluateError(str(exc), transaction_id=prop["tx_id"]) from None
            return result

    def endorse(self, ident: Identity, chaincode: str, function: str, args: Sequence[bytes],
                timestamp: tuple[int, int] | None = None) -> tuple[B.TxParts, bytes]:
        """Sign a proposal and collect the endorsements the policy requires; returns (tx, result)."""
        with self._lock:
            self._check_open()
            pb, sig, prop = self._proposal(ident, chaincode, function, args, timestamp)
            tx_id = prop["tx_id"]
            creator = self._check_proposal(pb, sig, prop, EndorseError)
            if tx_id in self._queued_ids or tx_id in self._status or self.store.tx_code(tx_id):
                raise EndorseError("duplicate transaction id", transaction_id=tx_id)
            if len(self._fresh_ids) > 100_000:  # endorsed, never submitted: bound the memory
                self._fresh_ids.clear()
            self._fresh_ids.add(tx_id)
            ts = (int(prop["timestamp"][0]), int(prop["timestamp"][1]))
            prop_hash = B.sha256_hex(pb)
            responses: list[bytes] = []
            endorsements: list[dict[str, str]] = []
            rwset: Any = None
            resp: dict[str, Any] = {}
            result = b""
            for org in self._endorsers(creator.msp_id):
                if responses and self.execution == "once":
                    endorsements.append({"msp_id": org.msp_id, "peer": org.peer_label,
                                         "signature": B.b64(self._peers[org.msp_id].sign(responses[0]))})
                    continue
                try:
                    out, rw = simulate(self.store, self.contracts, chaincode, function, args, creator,
                                       tx_id, ts, self.config.channel)
                except ContractError as exc:
                    raise EndorseError(str(exc), transaction_id=tx_id,
                                       details=[f"{org.peer_label}: chaincode response 500"]) from None
                if rwset is None:
                    result, rwset = out, rw
                    resp = {"proposal_hash": prop_hash, "chaincode": chaincode, "status": 200,
                            "payload": B.b64(result), "rwset": rw.to_json()}
                    responses.append(canonical_json(resp))
                elif out != result or rw != rwset:
                    # The response bytes are a pure function of (result, rwset): equal
                    # structures serialise identically, unequal ones must be refused.
                    raise EndorseError("endorsements differ between peers (non-deterministic chaincode)",
                                       transaction_id=tx_id, details=[org.peer_label])
                endorsements.append({"msp_id": org.msp_id, "peer": org.peer_label,
                                     "signature": B.b64(self._peers[org.msp_id].sign(responses[0]))})
            assert rwset is not None
            parts = B.TxParts(tx_id, pb, sig, prop, responses[0], resp, endorsements, rwset)
            if len(self._produced) > 100_000:  # endorsed, never submitted: bound the memory
                self._produced.clear()
            self._produced[tx_id] = (pb, sig, responses[0], [dict(e) for e in endorsements])
            return parts, result

    # -- ordering and commit ----------------------------------------------------
    def submit(self, parts: B.TxParts, result: bytes) -> "EmbeddedSubmitted":
        """Hand an endorsed transaction to the orderer; cut a block if the batch is full."""
        with self._lock:
            self._check_open()
            if parts.tx_id in self._queued_ids or parts.tx_id in self._status or (
                    parts.tx_id not in self._fresh_ids and self._committed(parts.tx_id)):
                raise SubmitError("duplicate transaction id: already ordered", transaction_id=parts.tx_id)
            env = parts.envelope()
            mine = self._produced.pop(parts.tx_id, None)
            produced_here = mine is not None and mine == (parts.proposal_bytes, parts.signature,
                                                          parts.response_bytes, parts.endorsements)
            if not produced_here:
                # Not (or no longer) what this process endorsed: commit what the envelope
                # bytes say, with every signature checked (see flush).
                try:
                    parts = B.parse_envelope(env)
                except (ValueError, KeyError, TypeError) as exc:
                    raise SubmitError(f"malformed transaction: {exc}", transaction_id=parts.tx_id) from None
            self._queue.append((parts, env, produced_here))
            self._queued_ids.add(parts.tx_id)
            if len(self._queue) >= self.max_batch:
                self.flush()
        return EmbeddedSubmitted(self, parts.tx_id, result)

    def flush(self, durable: bool = True) -> int:
        """Cut a block of everything queued, validate and commit it; returns the block number or -1.

        ``durable=False`` commits without fsync (visible to later simulations,
        survives a crash of this process); the next durable commit or
        :meth:`sync` makes it durable too.
        """
        with self._lock:
            if not self._queue:
                if durable:
                    self.sync()
                return -1
            queue, self._queue = self._queue, []
            fresh = self._fresh_ids
            number = self._height
            overlay = B.Overlay(self.store)
            seen: set[str] = set()
            codes: list[str] = []
            writes: list[tuple[str, str, bytes, int, int, str, int, int]] = []
            for txnum, (parts, _, produced_here) in enumerate(queue):
                code, _why = B.validate_tx(self.config, parts, overlay, seen, self._committed_at_flush,
                                           self.verify_signatures_at_commit or not produced_here,
                                           self._creators_ok)
                seen.add(parts.tx_id)
                codes.append(code)
                if code == B.VALID:
                    overlay.apply(parts.rwset, (number, txnum))
                    s, ns = parts.timestamp
                    for (cc, key), value in sorted(parts.rwset.writes.items()):
                        writes.append((cc, key, value, number, txnum, parts.tx_id, s, ns))
            data = B.pack_data([env for _, env, _ in queue])
            header = B.make_header(number, self._last_hash, data)
            try:
                self.store.append_block(number, header, data, B.make_metadata(codes), writes,
                                        # the tx index keeps the first occurrence of a tx id
                                        [(p.tx_id, i, c) for i, ((p, _, _), c) in enumerate(zip(queue, codes))
                                         if c != B.DUPLICATE_TXID],
                                        durable=durable)
            except Exception as exc:
                for parts, _, _ in queue:
                    self._queued_ids.discard(parts.tx_id)
                    fresh.discard(parts.tx_id)
                raise CommitStatusError(f"block {number} could not be written: {exc}") from exc
            self._height = number + 1
            if durable:
                self._durable_height = self._height
            self._last_hash = B.block_hash(header)
            for (parts, _, _), code in zip(queue, codes):
                self._queued_ids.discard(parts.tx_id)
                fresh.discard(parts.tx_id)
                if code != B.DUPLICATE_TXID:  # a tx id's status is that of its first occurrence
                    self._status[parts.tx_id] = Status(parts.tx_id, code, number)
            if len(self._status) > 100_000:
                self._status.clear()  # still answerable from the tx index
            return number

    def sync(self) -> None:
        """Make every committed block durable (one fsync) if some are not yet."""
        with self._lock:
            if self._durable_height < self._height:
                self.store.sync()
                self._durable_height = self._height

    def status(self, tx_id: str, durable: bool = True) -> Status:
        """Commit status of ``tx_id``; cuts a block if it is still queued.

        With ``durable`` (the default, and what "acknowledged" means) it returns
        only once the block is fsynced; ``durable=False`` returns as soon as the
        block is validated and visible to later transactions.
        """
        with self._lock:
            if tx_id in self._queued_ids:
                self.flush(durable)
            st = self._status.get(tx_id)
            if st is not None:
                if durable and st.block_number >= self._durable_height:
                    self.sync()
                return st
            row = self.store.tx_code(tx_id)
            if row is None:
                raise CommitStatusError(f"transaction {tx_id} is unknown to this ledger", transaction_id=tx_id)
            return Status(tx_id, row[2], row[0])

    def _committed(self, tx_id: str) -> bool:
        return self.store.tx_code(tx_id) is not None

    def _committed_at_flush(self, tx_id: str) -> bool:
        # A fresh id (see _fresh_ids) is in no earlier block; any other is looked up.
        return tx_id not in self._fresh_ids and self.store.tx_code(tx_id) is not None

    @property
    def height(self) -> int:
        return self._height

    def _check_open(self) -> None:
        if self._closed:
            raise GatewayError(f"ledger {self.path} is closed")

    def close(self) -> None:
        """Commit whatever is queued, then release the database and the lock."""
        if self._closed:
            return
        try:
            self.flush()
        finally:
            self._closed = True
            self.store.close()
            try:
                fcntl.flock(self._lockfile, fcntl.LOCK_UN)
            finally:
                self._lockfile.close()

    def __enter__(self) -> "EmbeddedLedger":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- client side (Gateway API of uwbledger.ledger.api) ---------------------------

def _as_bytes(args: Sequence[str | bytes]) -> list[bytes]:
    out = []
    for a in args:
        if isinstance(a, bytes):
            out.append(a)
        elif isinstance(a, str):
            out.append(a.encode("utf-8"))
        else:
            raise TypeError(f"transaction arguments must be str or bytes, got {type(a).__name__}")
    return out


class EmbeddedSubmitted:
    def __init__(self, ledger: EmbeddedLedger, tx_id: str, result: bytes) -> None:
        self._ledger = ledger
        self.transaction_id = tx_id
        self.result = result

    def get_status(self, timeout_s: float | None = None, *, durable: bool = True) -> Status:
        """Block until the transaction's block is committed (and fsynced, unless ``durable=False``)."""
        return self._ledger.status(self.transaction_id, durable)


class EmbeddedContract:
    def __init__(self, ledger: EmbeddedLedger, ident: Identity, chaincode_name: str) -> None:
        self._ledger = ledger
        self._ident = ident
        self.chaincode_name = chaincode_name

    def evaluate_transaction(self, function: str, *args: str | bytes) -> bytes:
        return self._ledger.evaluate(self._ident, self.chaincode_name, function, _as_bytes(args))

    def submit_async(self, function: str, *args: str | bytes) -> EmbeddedSubmitted:
        parts, result = self._ledger.endorse(self._ident, self.chaincode_name, function, _as_bytes(args))
        return self._ledger.submit(parts, result)

    def submit_transaction(self, function: str, *args: str | bytes) -> bytes:
        sub = self.submit_async(function, *args)
        status = sub.get_status()
        if not status.successful:
            raise CommitError(f"transaction {status.transaction_id} was invalidated: {status.code}",
                              transaction_id=status.transaction_id, code=status.code)
        return sub.result


class EmbeddedNetwork:
    def __init__(self, ledger: EmbeddedLedger, ident: Identity, name: str) -> None:
        self._ledger = ledger
        self._ident = ident
        self.name = name

    def get_contract(self, chaincode_name: str) -> EmbeddedContract:
        if chaincode_name not in self._ledger.contracts:
            raise GatewayError(f"chaincode {chaincode_name!r} is not deployed on {self.name} "
                               f"(deployed: {sorted(self._ledger.contracts)})")
        return EmbeddedContract(self._ledger, self._ident, chaincode_name)


class EmbeddedGateway:
    def __init__(self, ledger: EmbeddedLedger, ident: Identity) -> None:
        self._ledger = ledger
        self._ident = ident
        self.identity_name = ident.label

    def get_network(self, name: str = CHANNEL) -> EmbeddedNetwork:
        if name != self._ledger.config.channel:
            raise GatewayError(f"channel {name!r} does not exist (the ledger has {self._ledger.config.channel!r})")
        return EmbeddedNetwork(self._ledger, self._ident, name)

    def close(self) -> None:
        """Nothing to release per gateway; the ledger session owns the resources."""


# -- creation -------------------------------------------------------------------------

def create_ledger(path: str | os.PathLike[str], scenario: Any, *, policy: str = "majority",
                  max_batch: int = 64, channel: str = CHANNEL) -> None:
    """Create the organisations, identities, genesis block and deployed contracts for ``scenario``.

    ``scenario`` is a :class:`uwbledger.scenario.Scenario`. Node ownership and
    the role configuration are deployed as ordinary admin transactions
    (``pathtracking:SetNodes``, ``roleallocation:SetConfig`` by ``Org1/admin``
    -- the first organisation's admin).
    """
    root = Path(path)
    if (root / DB_NAME).exists():
        raise LedgerError(f"{root}: a ledger already exists here")
    B.required_endorsements(policy, len(scenario.orgs))  # validates the policy
    root.mkdir(parents=True, exist_ok=True)
    crypto = root / CRYPTO_DIR
    orgs = []
    for spec in scenario.orgs:
        ca = create_ca(spec.name, spec.msp_id)
        save_ca(crypto, ca)
        peer = None
        for user, role in USERS:
            ident = issue_identity(ca, user, role)
            save_identity(crypto, ident)
            if role == "peer":
                peer = ident
        assert peer is not None
        orgs.append(B.OrgConfig(spec.name, spec.msp_id, ca.cert_pem, peer.label, peer.cert_pem))
    config = B.ChannelConfig(channel, tuple(orgs), policy, (PATH_TRACKING, ROLE_ALLOCATION), max_batch,
                             getattr(scenario, "name", ""))
    data = B.pack_data([canonical_json(config.to_json())])
    header = B.make_header(0, B.ZERO_HASH, data)
    store = Store(root / DB_NAME)
    try:
        store.append_block(0, header, data, B.make_metadata([B.VALID]), [], [])
    finally:
        store.close()
    with EmbeddedLedger(root) as ledger:
        admin = ledger.gateway(f"{scenario.orgs[0].name}/admin").get_network(channel)
        nodes = {str(nd.id): scenario.owner_of(nd.id).msp_id for nd in scenario.nodes}
        admin.get_contract(PATH_TRACKING).submit_transaction(
            "SetNodes", canonical_json({"nodes": nodes}))
        admin.get_contract(ROLE_ALLOCATION).submit_transaction("SetConfig", canonical_json({
            "k": scenario.k, "always_active": list(scenario.always_active), "cost": scenario.cost,
            "solver": scenario.solver, "hysteresis": scenario.hysteresis, "source": "uwb"}))


def open_embedded_ledger(path: str | os.PathLike[str], scenario: Any = None, *, create: bool = True,
                         policy: str = "majority", **kwargs: Any) -> EmbeddedLedger:
    """Open the ledger at ``path``, creating it for ``scenario`` first if absent and ``create``."""
    root = Path(path)
    if not (root / DB_NAME).exists():
        if not create:
            raise LedgerError(f"{root}: no embedded ledger here and create=False")
        if scenario is None:
            from uwbledger.scenario import load_scenario
            scenario = load_scenario()
        create_ledger(root, scenario, policy=policy)
    ledger = EmbeddedLedger(root, **kwargs)
    if scenario is not None:
        want = sorted(o.msp_id for o in scenario.orgs)
        have = sorted(o.msp_id for o in ledger.config.orgs)
        if want != have:
            ledger.close()
            raise LedgerError(f"{root}: ledger organisations {have} differ from the scenario's {want}")
    return ledger
