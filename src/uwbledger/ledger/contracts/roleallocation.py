"""Chaincode ``roleallocation``: role configuration and active/passive assignments.

State:

- ``config`` -> ``{"n", "k", "always_active": [ids], "cost", "solver",
  "hysteresis", "source"}`` (canonical JSON), set by an admin.
- ``assign/<tick:15>`` -> one assignment; ``assign/latest`` -> the newest one
  (its key history is the history of assignments).

An assignment is ``{"tick", "active": [ids], "passive": [ids], "cost",
"inputs_hash", "n", "k", "tx_id", "tx_ts"}``; ``inputs_hash`` is the SHA-256
(hex) of the canonical JSON of everything the computation used: the
configuration, the positions (node, t_ms, x/y/z in mm) and the previous active
set. Roles are computed from the latest positions held by the ``pathtracking``
chaincode (read with ``invoke_chaincode``, so they join this transaction's read
set) with :func:`uwbledger.roles.allocate`; node ids map to array indices by
sorted node id. Positions are converted mm -> metres in the relative UWB frame.

Functions: ``SetConfig(json)`` (admin), ``GetConfig()``, ``AllocateRoles(tick)``
(any member: admin or client; with ``"trust": true`` in the configuration it first runs
``trust:Assess(tick)`` and never makes a suspect node active, always-active nodes excepted),
``GetAssignment([tick])`` (latest without an
argument), ``GetAssignmentHistory()``, ``GetAssignments(t0, t1)`` (tick range,
inclusive).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from typing import Any, Mapping, NamedTuple, Sequence

from uwbledger.ledger.api import PATH_TRACKING, ROLE_ALLOCATION, TRUST, ChaincodeStub, ContractError
from uwbledger.ledger.contracts._common import (
    MAX_INT,
    ROLE_ADMIN,
    ROLE_CLIENT,
    canonical_json,
    check_args,
    check_int,
    check_keys,
    json_str,
    parse_int_arg,
    parse_json,
    require_role,
)
from uwbledger.ledger.contracts._governance import GovernedContract
from uwbledger.ledger.contracts.pathtracking import SOURCES
# A plain import on both ledgers: the Fabric chaincode is served as a service by
# uwbledger.ledger.fabric.chaincode_server from this same installed package.
from uwbledger.roles import allocate
from uwbledger.roles.config import role_config_problem

CONFIG_KEY = "config"
LATEST_KEY = "assign/latest"
MAX_TICK = MAX_INT
MAX_RANGE = 10000


def assign_key(tick: int) -> str:
    return f"assign/{tick:015d}"


_DECODER = json.JSONDecoder()


def _load(raw: bytes) -> Any:
    """``json.loads`` of a value this contract stored (canonical ASCII JSON), without
    ``json.loads``'s encoding detection."""
    return _DECODER.decode(bytes(raw).decode("utf-8"))


# -- GetLatestAll, read in one pass --------------------------------------------------
# GetLatestAll embeds the stored records, which RecordPositions writes in one fixed
# canonical layout. One compiled pattern of that layout reads every entry (and, by
# rebuilding the document from what it matched, proves the whole document is exactly
# that: canonical JSON whose decoding gives these values). Any other document is decoded
# with json; tests/ledger/test_contracts.py checks both ways agree.
# Kept because the budget needs it (benchmarks/contract_exec.py, goal AllocateRoles <= 60 us per
# endorser, already missed on a loaded machine): on 2026-12-18 14:44 UTC (2 cores, load 17-24)
# AllocateRoles n = 8 took 145-181 us with this reader and 262-341 us decoding with json.
_R_INT = rb"(?:0|-?[1-9][0-9]{0,15})"  # an int as json.dumps writes it
_R_STR = rb'"[ !#-\[\]-~]*"'  # a JSON string json.dumps leaves as it is: printable ASCII, no '"' or '\'
_ENTRY_RE = re.compile(
    rb'(\{"node":(' + _R_INT + rb'),"record":(?:null|\{"msp":' + _R_STR + rb',"node":' + _R_INT
    + rb',"quality_ppm":' + _R_INT + rb',"source":' + _R_STR + rb',"t_ms":(' + _R_INT + rb'),"tick":' + _R_INT
    + rb',"tx_id":' + _R_STR + rb',"tx_ts":\[' + _R_INT + rb',' + _R_INT + rb'\],"x_mm":(' + _R_INT
    + rb'),"y_mm":(' + _R_INT + rb'),"z_mm":(' + _R_INT + rb')\})\})')


class LatestPositions(NamedTuple):
    """What AllocateRoles uses of a GetLatestAll document (node ids sorted as listed)."""

    ids: list[int]  #: every registered node, in document order
    missing: list[int]  #: nodes without a record
    #: canonical JSON of ``[[node, t_ms, x_mm, y_mm, z_mm], ...]`` of the nodes with a record
    rows_json: bytes
    #: their ``[[node, t_ms, x_mm, y_mm, z_mm], ...]``
    rows: list[list[int]]
    #: every value read is a plain int (always so for the documents GetLatestAll writes)
    plain: bool


def latest_positions(raw: bytes, source: str) -> LatestPositions:
    """Read a GetLatestAll document: equal to decoding ``json.loads(raw)["positions"]``
    (``e["node"]``, ``e["record"]["t_ms"]``, ...), which is what it does for any
    document not in the layout GetLatestAll writes. Raises ContractError if the
    document lacks the fields."""
    head, tail = b'{"positions":[', b'],"source":"%s"}' % source.encode("ascii")
    end = len(raw) - len(tail)
    if raw.startswith(head) and raw.endswith(tail):
        found = _ENTRY_RE.findall(raw, len(head), end)
        if b",".join([f[0] for f in found]) == raw[len(head):end]:  # the matches tile the document
            missing = [int(f[1]) for f in found if not f[2]]
            rows_json = b"[%s]" % b",".join([b"[%s,%s,%s,%s,%s]" % f[1:] for f in found if f[2]])
            rows = _DECODER.decode(rows_json.decode("ascii"))  # one C pass for every integer
            return LatestPositions([int(f[1]) for f in found] if missing else [r[0] for r in rows],
                                   missing, rows_json, rows, True)
    return _latest_positions_json(raw)


def _latest_positions_json(raw: bytes) -> LatestPositions:
    """:func:`latest_positions` of any document, by the json module."""
    try:
        entries = json.loads(raw)["positions"]
        ids = [e["node"] for e in entries]
        missing = [e["node"] for e in entries if e["record"] is None]
        rows = [[e["node"], e["record"]["t_ms"], e["record"]["x_mm"], e["record"]["y_mm"], e["record"]["z_mm"]]
                for e in entries if e["record"] is not None]
    except (ValueError, KeyError, TypeError) as exc:
        raise ContractError(f"{PATH_TRACKING}:GetLatestAll returned an unreadable document: {exc!r}") from None
    plain = all([type(v) is int for v in ids]) and all([type(v) is int for r in rows for v in r])
    return LatestPositions(ids, missing, canonical_json(rows), rows, plain)


def inputs_json(cfg_raw: bytes, rows_json: bytes, previous_active: Sequence[int] | None,
                suspects: Sequence[int] | None = None) -> bytes:
    """``canonical_json({"config": json.loads(cfg_raw), "positions": json.loads(rows_json),
    "previous_active": previous_active})`` from canonical parts (with ``"suspects": sorted
    ids`` as well when trust is on, i.e. ``suspects`` is not None).

    SetConfig, the only writer of the configuration, stores canonical_json, and
    canonical JSON decodes and re-encodes to itself, so ``cfg_raw`` is the config's
    canonical text. tests/ledger checks the equality with canonical_json.
    """
    if previous_active is None:
        prev = b"null"
    elif all([type(v) is int for v in previous_active]):
        prev = b"[%s]" % ",".join(map(str, previous_active)).encode("ascii")
    else:
        prev = canonical_json(previous_active)
    if suspects is not None:  # "suspects" sorts after "previous_active"
        return b'{"config":%s,"positions":%s,"previous_active":%s,"suspects":%s}' % (
            cfg_raw, rows_json, prev, canonical_json(sorted(suspects)))
    return b'{"config":%s,"positions":%s,"previous_active":%s}' % (cfg_raw, rows_json, prev)


def _suspects(stub: ChaincodeStub, tick: int, eligible: set[int]) -> list[int]:
    """Suspect node ids after ``trust:Assess(tick)`` (the check of the tick's evidence), within ``eligible``."""
    doc = json.loads(stub.invoke_chaincode(TRUST, [b"Assess", str(tick).encode("ascii")]))
    return sorted(n for n in doc["suspects"] if n in eligible)


def encode_assignment(a: Mapping[str, Any], *, ids_are_ints: bool = False) -> bytes:
    """``canonical_json(a)`` of an assignment, formatted directly when the types are
    the ones AllocateRoles makes (tested equal), by the generic encoder otherwise.
    ``ids_are_ints``: the caller knows ``active``/``passive`` hold plain ints."""
    tick, n, k, active, passive, cost, tx_ts = a["tick"], a["n"], a["k"], a["active"], a["passive"], a["cost"], \
        a["tx_ts"]
    if type(tick) is int and type(n) is int and type(k) is int and type(cost) is float and math.isfinite(cost) \
            and type(a["inputs_hash"]) is str and len(tx_ts) == 2 and type(tx_ts[0]) is int \
            and type(tx_ts[1]) is int and (ids_are_ints or all([type(v) is int for v in (*active, *passive)])):
        return _ASSIGNMENT_FMT % (",".join(map(str, active)).encode("ascii"), float.__repr__(cost).encode("ascii"),
                                  json_str(a["inputs_hash"]).encode("ascii"), k, n,
                                  ",".join(map(str, passive)).encode("ascii"), tick,
                                  json_str(a["tx_id"]).encode("ascii"), tx_ts[0], tx_ts[1])
    return canonical_json(dict(a))


#: keys in sorted order; json.dumps writes a finite float as float.__repr__ does
_ASSIGNMENT_FMT = (b'{"active":[%s],"cost":%s,"inputs_hash":%s,"k":%d,"n":%d,"passive":[%s],"tick":%d,'
                   b'"tx_id":%s,"tx_ts":[%d,%d]}')


class RoleAllocationContract(GovernedContract):
    """Computes and stores the active/passive roles from the positions on the ledger."""

    name = ROLE_ALLOCATION
    GOVERNED = ("SetConfig",)  # team-wide: direct only at deployment, then Propose/Approve (_governance.py)

    def _nodes(self, stub: ChaincodeStub) -> list[int]:
        raw = stub.invoke_chaincode(PATH_TRACKING, [b"GetNodes"])
        return sorted(int(k) for k in json.loads(raw)["nodes"])

    # -- configuration --------------------------------------------------
    def is_set(self, stub: ChaincodeStub, function: str) -> bool:
        return stub.get_state(CONFIG_KEY) is not None

    def _apply_SetConfig(self, stub: ChaincodeStub, fn: str, raw: bytes) -> bytes:
        body = check_keys(fn, "argument", parse_json(fn, "argument", raw),
                          {"k", "always_active", "cost"}, {"solver", "hysteresis", "source", "n", "trust"})
        nodes = self._nodes(stub)
        if not nodes:
            raise ContractError(f"{fn}: no nodes are registered in {PATH_TRACKING} (SetNodes first)")
        n = len(nodes)
        if "n" in body and check_int(fn, "n", body["n"], 1, MAX_INT) != n:
            raise ContractError(f"{fn}: n = {body['n']} but {n} nodes are registered")
        source = body.get("source", "uwb")
        if source not in SOURCES:
            raise ContractError(f"{fn}: source must be one of {list(SOURCES)}, got {source!r}")
        k, always, cost = body["k"], body["always_active"], body["cost"]
        solver, hysteresis = body.get("solver", "exhaustive"), body.get("hysteresis", 0.0)
        # the rules AllocateRoles' engine applies (one definition, uwbledger.roles.config), so a
        # configuration that commits is one every later allocation accepts
        problem = role_config_problem(k, always, cost, solver, hysteresis, nodes)
        if problem:
            raise ContractError(f"{fn}: {problem}")
        config = {
            "n": n,
            "k": k,
            "always_active": sorted(always),
            "cost": cost,
            "solver": solver,
            "hysteresis": float(hysteresis),
            "source": source,
        }
        if body.get("trust", False) is not False:  # stored only when on: configurations without it keep their bytes
            if body["trust"] is not True:
                raise ContractError(f"{fn}: trust must be true or false, got {body['trust']!r}")
            config["trust"] = True
        value = canonical_json(config)
        stub.put_state(CONFIG_KEY, value)
        return value

    def _fn_GetConfig(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 0)
        value = stub.get_state(CONFIG_KEY)
        if value is None:
            raise ContractError(f"{fn}: no configuration has been set (an admin must call SetConfig)")
        return value

    # -- allocation -----------------------------------------------------
    def _fn_AllocateRoles(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 1)
        require_role(stub, fn, (ROLE_ADMIN, ROLE_CLIENT))
        tick = parse_int_arg(fn, "tick", args[0], 0, MAX_TICK)
        raw_cfg = stub.get_state(CONFIG_KEY)
        if raw_cfg is None:
            raise ContractError(f"{fn}: no configuration has been set (an admin must call SetConfig)")
        raw_cfg = bytes(raw_cfg)
        cfg = _load(raw_cfg)
        prev_raw = stub.get_state(LATEST_KEY)
        prev = _load(prev_raw) if prev_raw is not None else None
        if prev is not None and tick <= prev["tick"]:
            raise ContractError(f"{fn}: tick {tick} is not after the latest assignment (tick {prev['tick']})")
        prev_active = None if prev is None else prev["active"]
        source = cfg["source"]
        latest = latest_positions(bytes(stub.invoke_chaincode(
            PATH_TRACKING, [b"GetLatestAll", source.encode()])), source)
        ids = latest.ids
        if len(ids) != cfg["n"]:
            raise ContractError(f"{fn}: configuration is for n = {cfg['n']} nodes but {len(ids)} are "
                                f"registered; an admin must call SetConfig again")
        if latest.missing:
            raise ContractError(f"{fn}: no {source} position recorded yet for node(s) {latest.missing}")
        index = {nid: i for i, nid in enumerate(ids)}
        unknown = [a for a in cfg["always_active"] if a not in index]
        if unknown:
            raise ContractError(f"{fn}: always-active node(s) {unknown} of the configuration are not registered; "
                                f"an admin must call SetConfig again")
        always_idx = tuple([index[a] for a in cfg["always_active"]])
        previous_idx = None
        if prev_active is not None and all(map(index.__contains__, prev_active)):
            previous_idx = tuple(sorted([index[a] for a in prev_active]))
        # trust: the consistency check of this tick's evidence runs now (trust:Assess); its suspects
        # are never made active (always-active nodes excepted: they are the frame)
        suspects = _suspects(stub, tick, set(index) - set(cfg["always_active"])) if cfg.get("trust") else None
        inputs_hash = hashlib.sha256(inputs_json(raw_cfg, latest.rows_json, prev_active, suspects)).hexdigest()

        import numpy as np  # deferred: only this function needs it

        rows = latest.rows
        try:  # x, y, z of [node, t_ms, x_mm, y_mm, z_mm] rows, mm -> metres
            positions_m = np.fromiter([v for r in rows for v in r[2:5]], np.float64, 3 * len(rows)
                                      ).reshape(len(rows), 3) / 1000.0
        except (ValueError, TypeError, IndexError) as exc:
            raise ContractError(f"{fn}: recorded positions are not numeric: {exc}") from None
        keep = list(range(len(ids))) if not suspects else [i for i, nid in enumerate(ids) if nid not in suspects]
        if len(keep) < cfg["k"]:
            raise ContractError(f"{fn}: only {len(keep)} nodes are not suspect ({sorted(suspects or ())} are), "
                                f"fewer than k = {cfg['k']}")
        always_sub = always_idx
        if len(keep) < len(ids):  # allocate among the others, indices mapped back below
            sub = {i: s for s, i in enumerate(keep)}
            positions_m = positions_m[keep]
            always_sub = tuple(sub[i] for i in always_idx)
            previous_idx = tuple(sub[i] for i in previous_idx) if previous_idx and set(previous_idx) <= sub.keys() \
                else None
        try:
            alloc = allocate(positions_m, cfg["k"], cost=cfg["cost"], always_active=always_sub,
                             solver=cfg["solver"], previous=previous_idx, hysteresis=cfg["hysteresis"])
        except (ValueError, KeyError, TypeError) as exc:
            raise ContractError(f"{fn}: role allocation failed: {exc}") from None
        active_idx = sorted([keep[int(a)] if 0 <= int(a) < len(keep) else -1 for a in alloc.active])
        cost = float(alloc.cost)
        if len(set(active_idx)) != cfg["k"] or (active_idx and not 0 <= active_idx[0] <= active_idx[-1] < len(ids)) \
                or not set(always_idx) <= set(active_idx) or not math.isfinite(cost):
            raise ContractError(f"{fn}: role allocation engine returned an invalid result "
                                f"(active {active_idx}, cost {cost}) for k = {cfg['k']}")
        active = [ids[i] for i in active_idx]
        active_set = set(active)
        passive = [nid for nid in ids if nid not in active_set]
        cost = round(cost, 9)  # so that the stored decimal is short and identical on every peer
        tx_id, tx_ts = stub.get_tx_id(), stub.get_tx_timestamp()
        k = cfg["k"]
        if latest.plain and type(k) is int and len(tx_ts) == 2 and type(tx_ts[0]) is int and type(tx_ts[1]) is int:
            # == encode_assignment(...) below for these types (every id an int): formatted at once
            value = _ASSIGNMENT_FMT % (",".join(map(str, active)).encode("ascii"), float.__repr__(cost).encode("ascii"),
                                       b'"%s"' % inputs_hash.encode("ascii"), k, len(ids),
                                       ",".join(map(str, passive)).encode("ascii"), tick,
                                       json_str(tx_id).encode("ascii"), tx_ts[0], tx_ts[1])
        else:
            value = encode_assignment({"tick": tick, "active": active, "passive": passive, "cost": cost,
                                       "inputs_hash": inputs_hash, "n": len(ids), "k": k, "tx_id": tx_id,
                                       "tx_ts": list(tx_ts)})
        stub.put_state(assign_key(tick), value)
        stub.put_state(LATEST_KEY, value)
        return value

    def _fn_GetAssignment(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, (0, 1))
        if not args or args[0] in (b"", b"latest"):
            value = stub.get_state(LATEST_KEY)
            if value is None:
                raise ContractError(f"{fn}: no assignment has been made yet")
            return value
        tick = parse_int_arg(fn, "tick", args[0], 0, MAX_TICK)
        value = stub.get_state(assign_key(tick))
        if value is None:
            raise ContractError(f"{fn}: no assignment for tick {tick}")
        return value

    def _fn_GetAssignments(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 2)
        t0 = parse_int_arg(fn, "t0", args[0], 0, MAX_TICK)
        t1 = parse_int_arg(fn, "t1", args[1], 0, MAX_TICK)
        if t1 < t0:
            raise ContractError(f"{fn}: t1 = {t1} is before t0 = {t0}")
        if t1 - t0 >= MAX_RANGE:
            raise ContractError(f"{fn}: range of {t1 - t0 + 1} ticks exceeds the limit of {MAX_RANGE}")
        out = [json.loads(v) for _, v in stub.get_state_by_range(assign_key(t0), assign_key(t1 + 1))]
        return canonical_json({"assignments": out})

    def _fn_GetAssignmentHistory(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 0)
        hist = [json.loads(h.value) for h in stub.get_history_for_key(LATEST_KEY) if not h.is_delete]
        return canonical_json({"assignments": hist})
