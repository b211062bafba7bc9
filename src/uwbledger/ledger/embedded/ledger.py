"""The embedded permissioned ledger: organisations' peers, an orderer and a committer in one process.

Transaction flow (as in Fabric, with all parties in one process):

1. The client (a :class:`~uwbledger.ledger.identity.Identity`) builds a
   proposal and signs it (ECDSA P-256).
2. The proposal is checked once for all in-process peers (they share one MSP):
   the creator's organisation is on the channel, its certificate is issued by
   that organisation's CA and valid now, its NodeOU is admin or client, the
   signature and the tx id are valid and the tx id is new.
3. One peer per organisation, as many organisations as the endorsement policy
   requires (default: a majority; the creator's organisation first), each
   **executes the chaincode independently** against the committed state. All
   responses (result + read-write set) must be byte-identical. Each peer then
   signs once per batch (:meth:`EmbeddedLedger.submit_batch`, e.g. one tick's
   records; a single submit is a batch of one): one ECDSA signature over the
   Merkle root of the responses it executed and endorsed in that batch, and
   every transaction carries its own Merkle path (format and argument:
   :mod:`uwbledger.ledger.embedded.blocks`, docs/ledger.md).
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
not endorsed here, or whose envelope bytes (proposal, client signature,
response, endorsements) differ from what :meth:`EmbeddedLedger.endorse`
produced (such a transaction is committed as its envelope bytes say,
re-parsed). A transaction endorsed here and submitted unchanged is committed
from the ledger's own copy of its parts (the caller receives a deep copy, so
changing its objects changes nothing) and is not re-verified: its client
signature was verified at endorsement (or, for a proposal the ledger signed
itself, see below) and its endorsements were produced moments earlier
by this process with keys it holds, so re-verifying would only re-check our own
work (Fabric's committer needs it because endorsements come from other
machines). ``verify_signatures_at_commit=True`` re-verifies everything.
``uwbledger ledger verify`` re-verifies every client and endorsement signature
from the stored bytes.

Proposal signatures at endorsement follow the same argument on the client
side. A proposal that :meth:`EmbeddedLedger._proposal` built and signed moments
ago with an :class:`~uwbledger.ledger.identity.Identity` this process holds is
not verified again if that identity's private key is proven to match the
public key of its certificate (compared once per Identity object, public
numbers; only a proven match is cached): an ECDSA signature made with the
certificate's own key over bytes we just produced verifies by construction,
so the check could only fail for a key that does not belong to the
certificate -- which is exactly what the key check rejects, with the same
"proposal signature does not verify" error. Everything else of the MSP check
(issuer chain, NodeOU, validity window, channel membership) runs as before,
and anything handed in from outside (:meth:`EmbeddedLedger.submit` of foreign
parts) is verified in full at commit. The peers' keys are checked against
their certificates when the ledger is opened.
"""

from __future__ import annotations

import copy
import datetime as _dt
import fcntl
import json
import os
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from uwbledger.errors import SAFE_NAME_PATTERN, UwbledgerError, describe_os_error, is_safe_name
from uwbledger.ledger.api import (
    CHANNEL,
    PATH_TRACKING,
    ROLE_ALLOCATION,
    TRUST,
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
from uwbledger.ledger.embedded.store import DB_NAME, NotALedgerError, Store, StoreError, sqlite_reason
from uwbledger.ledger.identity import (
    Identity,
    IdentityError,
    create_ca,
    issue_identity,
    load_identity,
    public_key_of,
    save_ca,
    save_identity,
    validity_of,
    verify_signature,
)

CRYPTO_DIR = "crypto"
LOCK_NAME = "LOCK"
USERS = (("admin", "admin"), ("client", "client"), ("peer0", "peer"))


class LedgerError(UwbledgerError):
    """The ledger directory cannot be created or opened; the message says why."""


class _Guard:
    """A re-entrant lock that, once acquired, first finishes the ledger's background fsync."""

    __slots__ = ("_rlock", "_ledger")

    def __init__(self, ledger: "EmbeddedLedger") -> None:
        self._rlock = threading.RLock()
        self._ledger = ledger

    def __enter__(self) -> "_Guard":
        self._rlock.acquire()
        try:
            if self._ledger._pending_sync is not None:
                self._ledger._wait_sync()
        except BaseException:
            self._rlock.release()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._rlock.release()


class EmbeddedLedger:
    """An open embedded ledger (one process holds it, guarded by a lock file)."""

    backend = "embedded"

    def __init__(self, path: str | os.PathLike[str], *, verify_signatures_at_commit: bool = False,
                 max_batch: int | None = None, execution: str = "each", readonly: bool = False) -> None:
        """Open the ledger at ``path``.

        ``readonly``: open the database with SQLite's ``mode=ro`` and take no lock: only
        evaluations (queries) are possible and the files are never changed, even beside a
        live writer (``uwbledger ledger invoke --evaluate``).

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
        self.readonly = readonly
        self._lockfile: Any = None
        if not readonly:
            try:
                self._lockfile = open(self.path / LOCK_NAME, "a+")
            except OSError as exc:
                raise LedgerError(f"cannot open the ledger for writing: {describe_os_error(exc)}") from None
            try:
                fcntl.flock(self._lockfile, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                self._lockfile.close()
                raise LedgerError(f"{self.path}: the ledger is open in another process") from None
        try:
            self._open(db, verify_signatures_at_commit, max_batch)
        except BaseException as exc:
            if hasattr(self, "store"):
                self.store.close()
            self._unlock()
            if isinstance(exc, (NotALedgerError, StoreError)):
                raise LedgerError(str(exc)) from None
            if isinstance(exc, (KeyError, ValueError, TypeError, IndexError)) and not isinstance(exc, UwbledgerError):
                raise LedgerError(f"{db}: not a uwbledger ledger (unreadable genesis block: "
                                  f"{type(exc).__name__})") from None
            raise
        self._closed = False

    def _unlock(self) -> None:
        if self._lockfile is not None:
            try:
                fcntl.flock(self._lockfile, fcntl.LOCK_UN)
            finally:
                self._lockfile.close()
                self._lockfile = None

    def _open(self, db: Path, verify_signatures_at_commit: bool, max_batch: int | None) -> None:
        self.store = Store(db, readonly=self.readonly)
        genesis = self.store.block(0)
        if genesis is None:
            raise LedgerError(f"{db}: the database has no genesis block")
        header, data, _ = genesis
        self.config = B.ChannelConfig.from_json(json.loads(B.unpack_data(data)[0]))
        self.max_batch = int(max_batch or self.config.max_batch)
        self.verify_signatures_at_commit = verify_signatures_at_commit
        self.contracts = all_contracts()
        self._height = self.store.height()
        if not self.readonly:
            self.store.sync()  # blocks a crashed process committed without fsync become durable now
        self._durable_height = self._height
        last = self.store.block(self._height - 1)
        assert last is not None
        self._last_hash = B.block_hash(last[0])
        #: the ledger's re-entrant lock; entering it first finishes a background fsync
        #: (sync_in_background), so the database connection is never used by two threads at once
        self._lock = _Guard(self)
        self._pending_sync: tuple[Any, int] | None = None  # (future, height it makes durable)
        self._sync_thread: Any = None
        self._queue: list[tuple[B.TxParts, bytes, bool]] = []  # (tx, envelope, produced here)
        self._queued_ids: set[str] = set()
        #: In-memory index of the tx index: hash() of every tx id in the txs table (loaded at open,
        #: extended by every commit; only this process writes the database -- lock file). A miss
        #: means "not committed" without asking SQLite; a hit (a replay, or a 64-bit hash
        #: collision) is confirmed by the tx index. About 60 bytes per committed transaction.
        self._tx_hashes: set[int] = {hash(t) for t in self.store.tx_ids()}
        #: what endorse() produced, by tx id: (envelope bytes, a private copy of the parts); a
        #: submitted transaction whose envelope differs (or that was not endorsed here) is
        #: committed as its bytes say with all its signatures verified again at commit, one that
        #: equals it is committed from the private copy (whatever the caller did to its objects)
        self._produced: dict[str, tuple[bytes, B.TxParts]] = {}
        self._status: dict[str, Status] = {}
        self._identities: dict[str, Identity] = {}
        self._peers: dict[str, Identity] = {}
        #: creator certificates that passed the MSP check -> their validity window
        self._known_certs: dict[tuple[str, bytes], tuple[_dt.datetime, _dt.datetime]] = {}
        self._creators_ok: set[tuple[str, bytes]] = set()
        self._endorser_sets: dict[str, list[B.OrgConfig]] = {}  # config is fixed while open
        #: Identity objects whose private key was proven to match their certificate, by id()
        #: (the object is kept so that its id cannot be reused): see _key_matches
        self._keys_ok: dict[int, Identity] = {}
        self._creator_json: dict[int, tuple[Identity, str]] = {}  # by id(): (identity, creator JSON)
        for org in self.config.orgs:
            peer = self.identity(org.peer_label)
            if peer.cert_pem != org.peer_cert_pem:
                raise LedgerError(f"{org.peer_label}: certificate on disk differs from the channel config")
            if not self._key_matches(peer):
                # Endorsements produced here are not re-verified at commit (module docstring),
                # which relies on every peer key matching its certificate: refuse to open.
                raise LedgerError(f"{org.peer_label}: private key on disk does not match its certificate")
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
        creator = self._creator_json.get(id(ident))
        if creator is None or creator[0] is not ident:
            creator = self._creator_json[id(ident)] = (ident, B.creator_json(ident.msp_id, ident.cert_pem))
        # == canonical_json(prop), formatted directly (blocks.proposal_bytes)
        pb = B.proposal_bytes(self.config.channel, chaincode, function, prop["args"], prop["tx_id"], prop["nonce"],
                              (int(timestamp[0]), int(timestamp[1])), creator[1])
        return pb, ident.sign(pb), prop

    def _key_matches(self, ident: Identity) -> bool:
        """True if ``ident``'s private key is the key of its certificate (checked once per object)."""
        if id(ident) in self._keys_ok:
            return True
        try:
            ok = ident.key.public_key().public_numbers() == public_key_of(ident.cert_pem).public_numbers()
        except (IdentityError, ValueError):
            ok = False
        if ok:
            self._keys_ok[id(ident)] = ident
        return ok

    def _check_proposal(self, pb: bytes, sig: bytes, prop: dict[str, Any], err: type[GatewayError],
                        signer: Identity | None = None) -> Creator:
        """The in-process peers' shared MSP check of a signed proposal.

        ``signer``: the identity whose key :meth:`_proposal` just signed ``pb``
        with; if its key is proven to match its certificate the signature is
        not verified again (see the module docstring), otherwise it is.
        """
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
        if signer is not None and signer.cert_pem == cert and self._key_matches(signer):
            pass  # signed here, moments ago, by the key of this very certificate
        elif not verify_signature(cert, sig, pb):
            why = ("access denied: proposal signature does not verify"
                   + (f" (the private key of {signer.label} does not match its certificate)"
                      if signer is not None else ""))
            raise err(why, transaction_id=tx_id)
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
            creator = self._check_proposal(pb, sig, prop, EvaluateError, ident)
            try:
                result, _ = simulate(self.store, self.contracts, chaincode, function, args, creator,
                                     prop["tx_id"], tuple(prop["timestamp"]), self.config.channel)
            except ContractError as exc:
                raise EvaluateError(str(exc), transaction_id=prop["tx_id"]) from None
            return result

    def _is_committed(self, tx_id: str) -> bool:
        """True if ``tx_id`` is in the tx index (asked only when its hash is in the in-memory index)."""
        return hash(tx_id) in self._tx_hashes and self.store.tx_code(tx_id) is not None

    def _simulate(self, ident: Identity, chaincode: str, function: str, args: Sequence[bytes],
                  timestamp: tuple[int, int] | None) -> "_Simulated":
        """Sign a proposal, check it, and execute it on every endorsing peer (raises EndorseError)."""
        pb, sig, prop = self._proposal(ident, chaincode, function, args, timestamp)
        tx_id = prop["tx_id"]
        creator = self._check_proposal(pb, sig, prop, EndorseError, ident)
        if tx_id in self._queued_ids or tx_id in self._status or self._is_committed(tx_id):
            raise EndorseError("duplicate transaction id", transaction_id=tx_id)
        ts = (int(prop["timestamp"][0]), int(prop["timestamp"][1]))
        orgs = self._endorsers(creator.msp_id)
        response = b""
        rwset: Any = None
        resp: dict[str, Any] = {}
        result = b""
        for org in orgs:
            if rwset is not None and self.execution == "once":
                break
            try:
                out, rw = simulate(self.store, self.contracts, chaincode, function, args, creator,
                                   tx_id, ts, self.config.channel)
            except ContractError as exc:
                raise EndorseError(str(exc), transaction_id=tx_id,
                                   details=[f"{org.peer_label}: chaincode response 500"]) from None
            if rwset is None:
                result, rwset = out, rw
                resp = {"proposal_hash": B.sha256_hex(pb), "chaincode": chaincode, "status": 200,
                        "payload": B.b64(result), "rwset": rw.to_json()}
                response = canonical_json(resp)
            elif out != result or rw != rwset:
                # The response bytes are a pure function of (result, rwset): equal
                # structures serialise identically, unequal ones must be refused.
                raise EndorseError("endorsements differ between peers (non-deterministic chaincode)",
                                   transaction_id=tx_id, details=[org.peer_label])
        assert rwset is not None
        return _Simulated(tx_id, pb, sig, prop, response, resp, rwset, result, orgs)

    def _endorse_batch(self, calls: Sequence[tuple[Identity, str, str, Sequence[bytes], tuple[int, int] | None]]
                       ) -> list[tuple[B.TxParts, bytes, bytes] | EndorseError]:
        """Endorse every call: each endorsing peer executes each transaction it endorses, then signs
        ONE Merkle root over the responses it endorsed in this batch (see blocks.py, batch signing).

        Returns per call (tx, result, envelope bytes) or the EndorseError that refused it (the
        others go on).
        """
        done: list[_Simulated] = []
        out: list[tuple[B.TxParts, bytes, bytes] | EndorseError] = []
        for ident, chaincode, function, args, timestamp in calls:
            try:
                done.append(self._simulate(ident, chaincode, function, args, timestamp))
                out.append(None)  # type: ignore[arg-type]  # filled below
            except EndorseError as exc:
                out.append(exc)
        by_peer: dict[str, list[int]] = {}  # msp id -> indices in done, in batch order
        for j, sim in enumerate(done):
            for org in sim.orgs:
                by_peer.setdefault(org.msp_id, []).append(j)
        ends: list[dict[str, tuple[dict[str, Any], str]]] = [{} for _ in done]
        leaves = [B.merkle_leaf(sim.response) for sim in done]
        #: peers that endorsed the same transactions share one tree (same leaves, same paths)
        trees: dict[tuple[int, ...], tuple[bytes, list[list[str]]]] = {}
        for msp_id, js in by_peer.items():
            key = tuple(js)
            tree = trees.get(key)
            if tree is None:
                root, paths = B.merkle_tree([leaves[j] for j in js])
                tree = trees[key] = (root, [[B.b64(h) for h in path] for path in paths])
            root, paths64 = tree
            peer = self._peers[msp_id]
            size = len(js)
            sig = B.b64(peer.sign(B.batch_message(self.config.channel, size, root)))
            for index, (j, path64) in enumerate(zip(js, paths64)):
                ends[j][msp_id] = ({"msp_id": msp_id, "peer": peer.label, "signature": sig,
                                    "batch": {"index": index, "size": size, "path": list(path64)}},
                                   B.endorsement_json(msp_id, peer.label, sig, index, size, path64))
        it = iter(range(len(done)))
        for k, slot in enumerate(out):
            if slot is None:
                j = next(it)
                sim = done[j]
                mine = [ends[j][o.msp_id] for o in sim.orgs]
                parts = B.TxParts(sim.tx_id, sim.pb, sim.sig, sim.prop, sim.response, sim.resp,
                                  [e for e, _ in mine], sim.rwset)
                env = B.envelope_bytes(sim.pb, sim.sig, sim.response, (), [js for _, js in mine])
                out[k] = (parts, sim.result, env)
        return out

    def endorse(self, ident: Identity, chaincode: str, function: str, args: Sequence[bytes],
                timestamp: tuple[int, int] | None = None) -> tuple[B.TxParts, bytes]:
        """Sign a proposal and collect the endorsements the policy requires (a batch of one);
        returns (tx, result) for :meth:`submit`. Raises EndorseError."""
        with self._lock:
            self._check_open()
            got = self._endorse_batch([(ident, chaincode, function, args, timestamp)])[0]
            if isinstance(got, EndorseError):
                raise got
            parts, result, env = got
            if len(self._produced) > 100_000:  # endorsed, never submitted: bound the memory
                self._produced.clear()
            self._produced[parts.tx_id] = (env, parts)
            return copy.deepcopy(parts), result  # the caller's objects are not the ones committed

    def _submit_own(self, ident: Identity, chaincode: str, function: str,
                    args: Sequence[bytes]) -> "EmbeddedSubmitted":
        """endorse() + submit() of a batch of one whose parts never leave this object."""
        with self._lock:
            self._check_open()
            got = self._endorse_batch([(ident, chaincode, function, args, None)])[0]
            if isinstance(got, EndorseError):
                raise got
            parts, result, env = got
            self._enqueue(parts, env, True)
            return EmbeddedSubmitted(self, parts.tx_id, result)

    def submit_batch(self, calls: Sequence[tuple[Any, str, Sequence[str | bytes]]]
                     ) -> list["EmbeddedSubmitted | EmbeddedFailed"]:
        """Endorse ``[(contract, function, args), ...]`` as one batch and queue them together (one block).

        ``contract`` is one of this ledger's contracts (``ledger.gateway("Org2/client")
        .get_network().get_contract("pathtracking")``). Every endorsing peer executes every
        transaction it endorses and signs one Merkle root per batch (see
        :mod:`uwbledger.ledger.embedded.blocks`). Mirrors the Fabric session's
        ``submit_batch``: one object per call, in order; a call whose endorsement failed is not
        submitted and its object raises that error from ``get_status``; the others are submitted.
        A malformed call (not a contract of this ledger, arguments not str/bytes) raises before
        anything is endorsed.
        """
        prepared = []
        for n, call in enumerate(calls):
            try:
                contract, function, args = call
            except (TypeError, ValueError):
                raise GatewayError(f"submit_batch call {n}: expected (contract, function, args), got {call!r}") from None
            if not isinstance(contract, EmbeddedContract) or contract._ledger is not self:
                raise GatewayError(f"submit_batch call {n}: {contract!r} is not a contract of this ledger")
            if not isinstance(function, str):
                raise GatewayError(f"submit_batch call {n}: function name must be a str, got {function!r}")
            prepared.append((contract._ident, contract.chaincode_name, function, _as_bytes(args), None))
        with self._lock:
            self._check_open()
            subs: list[EmbeddedSubmitted | EmbeddedFailed] = []
            for got in self._endorse_batch(prepared):
                if isinstance(got, EndorseError):
                    subs.append(EmbeddedFailed(got))
                    continue
                parts, result, env = got
                self._enqueue(parts, env, True)
                subs.append(EmbeddedSubmitted(self, parts.tx_id, result))
            return subs

    # -- ordering and commit ----------------------------------------------------
    def submit(self, parts: B.TxParts, result: bytes) -> "EmbeddedSubmitted":
        """Hand an endorsed transaction to the orderer; cut a block if the batch is full."""
        with self._lock:
            self._check_open()
            if parts.tx_id in self._queued_ids or parts.tx_id in self._status or self._is_committed(parts.tx_id):
                raise SubmitError("duplicate transaction id: already ordered", transaction_id=parts.tx_id)
            env = parts.envelope()
            mine = self._produced.pop(parts.tx_id, None)
            produced_here = mine is not None and mine[0] == env
            if produced_here:
                parts = mine[1]  # our own copy: the caller may have changed its rwset or dicts
            else:
                # Not (or no longer) what this process endorsed: commit what the envelope
                # bytes say, with every signature checked (see flush).
                try:
                    parts = B.parse_envelope(env)
                except (ValueError, KeyError, TypeError) as exc:
                    raise SubmitError(f"malformed transaction: {exc}", transaction_id=parts.tx_id) from None
            self._enqueue(parts, env, produced_here)
        return EmbeddedSubmitted(self, parts.tx_id, result)

    def _enqueue(self, parts: B.TxParts, env: bytes, produced_here: bool) -> None:
        """Queue one transaction at the orderer (lock held); cut a block if the batch is full."""
        if self.readonly:
            raise SubmitError(f"ledger {self.path} is open read-only: only evaluations are possible",
                              transaction_id=parts.tx_id)
        self._queue.append((parts, env, produced_here))
        self._queued_ids.add(parts.tx_id)
        if len(self._queue) >= self.max_batch:
            self.flush()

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
            number = self._height
            overlay = B.Overlay(self.store)
            seen: set[str] = set()
            codes: list[str] = []
            writes: list[tuple[str, str, bytes, int, int, str, int, int]] = []
            for txnum, (parts, _, produced_here) in enumerate(queue):
                code, _why = B.validate_tx(self.config, parts, overlay, seen, self._is_committed,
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
                raise CommitStatusError(f"block {number} could not be written: {exc}") from exc
            self._height = number + 1
            if durable:
                self._durable_height = self._height
            self._last_hash = B.block_hash(header)
            for (parts, _, _), code in zip(queue, codes):
                self._queued_ids.discard(parts.tx_id)
                if code != B.DUPLICATE_TXID:  # a tx id's status is that of its first occurrence
                    self._status[parts.tx_id] = Status(parts.tx_id, code, number)
                    self._tx_hashes.add(hash(parts.tx_id))
            if len(self._status) > 100_000:
                self._status.clear()  # still answerable from the tx index
            return number

    def sync(self) -> None:
        """Make every committed block durable (one fsync) if some are not yet."""
        with self._lock:
            if self._durable_height < self._height:
                self.store.sync()
                self._durable_height = self._height

    def sync_in_background(self) -> None:
        """Start making every committed block durable (one fsync) on a helper thread.

        For a caller that has work to do before its next ledger call (the 5 Hz
        loop simulates and localizes the next tick meanwhile): SQLite releases
        the GIL while it writes and fsyncs, so the disk wait overlaps that work.
        Nothing else touches the database until the fsync is done: every other
        method of this ledger waits for it first (and raises
        :class:`CommitStatusError` if it failed), so the next call -- or
        :meth:`close` -- is the point where the blocks committed so far are
        acknowledged as durable. A status asked with ``durable=True`` never
        returns before its block is fsynced, as before.
        """
        with self._lock:
            self._check_open()
            if self._durable_height >= self._height:
                return
            if self._sync_thread is None:
                from concurrent.futures import ThreadPoolExecutor

                self._sync_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="uwbledger-fsync")
            self._pending_sync = (self._sync_thread.submit(self.store.sync), self._height)

    def _wait_sync(self) -> None:
        """Finish the background fsync, if one is running (called on entering the lock)."""
        pending, self._pending_sync = self._pending_sync, None
        if pending is None:
            return
        future, height = pending
        try:
            future.result()
        except Exception as exc:
            raise CommitStatusError(f"background fsync of blocks below {height} failed: {exc}") from exc
        self._durable_height = max(self._durable_height, height)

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
            self.flush()  # (entering the lock finishes a background fsync first)
        finally:
            self._closed = True
            if self._sync_thread is not None:
                self._sync_thread.shutdown(wait=True)
                self._sync_thread = None
            self.store.close()
            self._unlock()

    def __enter__(self) -> "EmbeddedLedger":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- client side (Gateway API of uwbledger.ledger.api) ---------------------------

@dataclass(frozen=True, slots=True)
class _Simulated:
    """One transaction executed by its endorsing peers, not yet signed by them."""

    tx_id: str
    pb: bytes
    sig: bytes
    prop: dict[str, Any]
    response: bytes
    resp: dict[str, Any]
    rwset: Any
    result: bytes
    orgs: list[B.OrgConfig]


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


class EmbeddedFailed:
    """A call of :meth:`EmbeddedLedger.submit_batch` whose endorsement was refused (nothing submitted)."""

    def __init__(self, error: GatewayError) -> None:
        self.error = error
        self.transaction_id = error.transaction_id or ""

    @property
    def result(self) -> bytes:
        raise self.error

    def get_status(self, timeout_s: float | None = None, *, durable: bool = True) -> Status:
        """Raise the endorsement error of this call."""
        raise self.error


class EmbeddedContract:
    def __init__(self, ledger: EmbeddedLedger, ident: Identity, chaincode_name: str) -> None:
        self._ledger = ledger
        self._ident = ident
        self.chaincode_name = chaincode_name

    def evaluate_transaction(self, function: str, *args: str | bytes) -> bytes:
        return self._ledger.evaluate(self._ident, self.chaincode_name, function, _as_bytes(args))

    def submit_async(self, function: str, *args: str | bytes) -> EmbeddedSubmitted:
        return self._ledger._submit_own(self._ident, self.chaincode_name, function, _as_bytes(args))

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
    if root.exists() and not root.is_dir():
        raise LedgerError(f"{root}: is a file, not a folder")
    for name in (CRYPTO_DIR, DB_NAME + "-wal", DB_NAME + "-journal"):
        if os.path.lexists(root / name):
            raise LedgerError(f"{root / name} already exists; refusing to create a ledger over it")
    for spec in scenario.orgs:
        for what, value in (("organisation name", spec.name), ("MSP id", spec.msp_id)):
            if not is_safe_name(value):
                raise LedgerError(f"{what} {value!r} is not a safe identifier (pattern {SAFE_NAME_PATTERN})")
    B.required_endorsements(policy, len(scenario.orgs))  # validates the policy
    created_root = not root.exists()
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LedgerError(f"cannot create the ledger folder: {describe_os_error(exc)}") from None
    try:
        _create(root, scenario, policy, max_batch, channel)
    except BaseException as exc:
        # a failed start leaves nothing behind: what this call created goes again
        _remove_created(root, created_root)
        if isinstance(exc, OSError) and not isinstance(exc, UwbledgerError):
            raise LedgerError(f"cannot create the ledger: {describe_os_error(exc)}") from None
        if isinstance(exc, sqlite3.Error):
            raise LedgerError(f"cannot create the ledger: {sqlite_reason(exc)}") from None
        raise


def _remove_created(root: Path, created_root: bool) -> None:
    import shutil

    if created_root:
        shutil.rmtree(root, ignore_errors=True)
        return
    shutil.rmtree(root / CRYPTO_DIR, ignore_errors=True)
    for name in (DB_NAME, DB_NAME + "-wal", DB_NAME + "-shm", LOCK_NAME):
        try:
            os.unlink(root / name)
        except OSError:
            pass


def _create(root: Path, scenario: Any, policy: str, max_batch: int, channel: str) -> None:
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
    config = B.ChannelConfig(channel, tuple(orgs), policy, (PATH_TRACKING, ROLE_ALLOCATION, TRUST), max_batch,
                             getattr(scenario, "name", ""))
    data = B.pack_data([canonical_json(config.to_json())])
    header = B.make_header(0, B.ZERO_HASH, data)
    store = Store(root / DB_NAME, create=True)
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
