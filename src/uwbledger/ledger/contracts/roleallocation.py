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
(any member: admin or client), ``GetAssignment([tick])`` (latest without an
argument), ``GetAssignmentHistory()``, ``GetAssignments(t0, t1)`` (tick range,
inclusive).
"""

from __future__ import annotations

import hashlib
import importlib
import json
import math
from functools import lru_cache
from types import MappingProxyType
from typing import Any, Mapping, Sequence

from uwbledger.ledger.api import PATH_TRACKING, ROLE_ALLOCATION, ChaincodeStub, ContractError
from uwbledger.ledger.contracts._common import (
    ContractBase,
    MAX_INT,
    ROLE_ADMIN,
    ROLE_CLIENT,
    canonical_json,
    check_args,
    check_int,
    check_keys,
    check_number,
    parse_int_arg,
    parse_json,
    require_role,
)
from uwbledger.ledger.contracts.pathtracking import SOURCES

CONFIG_KEY = "config"
LATEST_KEY = "assign/latest"
MAX_TICK = MAX_INT
MAX_NAME = 64
MAX_RANGE = 10000


def assign_key(tick: int) -> str:
    return f"assign/{tick:015d}"


def _name(fn: str, what: str, value: Any) -> str:
    if not isinstance(value, str) or not (1 <= len(value) <= MAX_NAME) or not value.isascii() \
            or not all(c.isalnum() or c in "-_." for c in value):
        raise ContractError(f"{fn}: {what} must be a short ASCII name, got {value!r}")
    return value


def _roles_module():
    """The role allocation engine :mod:`uwbledger.roles` (loud if it is missing)."""
    try:
        roles = importlib.import_module("uwbledger.roles")
        roles.allocate, roles.COSTS, roles.SOLVERS  # noqa: B018 - the names the contract needs
        return roles
    except (ImportError, AttributeError) as exc:
        raise ContractError(f"role allocation engine uwbledger.roles is not available: {exc}") from None


@lru_cache(maxsize=64)
def _decode_latest_all(raw: bytes) -> tuple[tuple[Any, Mapping[str, Any] | None], ...]:
    """``[(e["node"], e["record"]) for e in json.loads(raw)["positions"]]``, memoised.

    A pure function of the ``GetLatestAll`` bytes with an immutable result
    (records are read-only mappings): every endorsing peer decodes the same
    bytes. Its cost was a large share of an allocation.
    """
    return tuple((e["node"], MappingProxyType(e["record"]) if isinstance(e["record"], dict) else e["record"])
                 for e in json.loads(raw)["positions"])


class RoleAllocationContract(ContractBase):
    """Computes and stores the active/passive roles from the positions on the ledger."""

    name = ROLE_ALLOCATION

    def _nodes(self, stub: ChaincodeStub) -> list[int]:
        raw = stub.invoke_chaincode(PATH_TRACKING, [b"GetNodes"])
        return sorted(int(k) for k in json.loads(raw)["nodes"])

    # -- configuration --------------------------------------------------
    def _fn_SetConfig(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 1)
        require_role(stub, fn, (ROLE_ADMIN,))
        body = check_keys(fn, "argument", parse_json(fn, "argument", args[0]),
                          {"k", "always_active", "cost"}, {"solver", "hysteresis", "source", "n"})
        nodes = self._nodes(stub)
        if not nodes:
            raise ContractError(f"{fn}: no nodes are registered in {PATH_TRACKING} (SetNodes first)")
        n = len(nodes)
        if "n" in body and check_int(fn, "n", body["n"], 1, MAX_INT) != n:
            raise ContractError(f"{fn}: n = {body['n']} but {n} nodes are registered")
        always = body["always_active"]
        if not isinstance(always, list):
            raise ContractError(f"{fn}: always_active must be a list of node ids")
        always_ids = []
        for a in always:
            a = check_int(fn, "always_active entry", a, 1, MAX_INT)
            if a not in nodes:
                raise ContractError(f"{fn}: always_active: unknown node {a}")
            if a in always_ids:
                raise ContractError(f"{fn}: always_active: node {a} listed twice")
            always_ids.append(a)
        k = check_int(fn, "k", body["k"], 1, n)
        if k < len(always_ids):
            raise ContractError(f"{fn}: k = {k} is smaller than the {len(always_ids)} always-active nodes")
        source = body.get("source", "uwb")
        if source not in SOURCES:
            raise ContractError(f"{fn}: source must be one of {list(SOURCES)}, got {source!r}")
        cost = _name(fn, "cost", body["cost"])
        solver = _name(fn, "solver", body.get("solver", "exhaustive"))
        roles = _roles_module()
        if cost not in roles.COSTS:
            raise ContractError(f"{fn}: unknown cost {cost!r} (known: {sorted(roles.COSTS)})")
        if solver not in roles.SOLVERS:
            raise ContractError(f"{fn}: unknown solver {solver!r} (known: {sorted(roles.SOLVERS)})")
        config = {
            "n": n,
            "k": k,
            "always_active": sorted(always_ids),
            "cost": cost,
            "solver": solver,
            "hysteresis": check_number(fn, "hysteresis", body.get("hysteresis", 0.0), 0.0, 1e6),
            "source": source,
        }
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
        cfg = json.loads(raw_cfg)
        prev_raw = stub.get_state(LATEST_KEY)
        prev = json.loads(prev_raw) if prev_raw is not None else None
        if prev is not None and tick <= prev["tick"]:
            raise ContractError(f"{fn}: tick {tick} is not after the latest assignment (tick {prev['tick']})")
        entries = _decode_latest_all(bytes(stub.invoke_chaincode(
            PATH_TRACKING, [b"GetLatestAll", cfg["source"].encode()])))
        ids = [node for node, _ in entries]
        if len(ids) != cfg["n"]:
            raise ContractError(f"{fn}: configuration is for n = {cfg['n']} nodes but {len(ids)} are "
                                f"registered; an admin must call SetConfig again")
        missing = [node for node, rec in entries if rec is None]
        if missing:
            raise ContractError(f"{fn}: no {cfg['source']} position recorded yet for node(s) {missing}")
        records = [rec for _, rec in entries]
        pos_mm = [[r["x_mm"], r["y_mm"], r["z_mm"]] for r in records]  # type: ignore[index]
        index = {nid: i for i, nid in enumerate(ids)}
        always_idx = [index[a] for a in cfg["always_active"]]
        previous_idx = None
        if prev is not None and all(a in index for a in prev["active"]):
            previous_idx = sorted(index[a] for a in prev["active"])
        inputs = {
            "config": cfg,
            "positions": [[node, r["t_ms"], *p] for node, r, p in zip(ids, records, pos_mm)],  # type: ignore[index]
            "previous_active": None if prev is None else prev["active"],
        }
        inputs_hash = hashlib.sha256(canonical_json(inputs)).hexdigest()

        import numpy as np  # deferred: only this function needs it

        positions_m = np.asarray(pos_mm, dtype=np.float64) / 1000.0
        allocate = _roles_module().allocate
        try:
            alloc = allocate(positions_m, cfg["k"], cost=cfg["cost"], always_active=always_idx,
                             solver=cfg["solver"], previous=previous_idx, hysteresis=cfg["hysteresis"])
        except (ValueError, KeyError, TypeError) as exc:
            raise ContractError(f"{fn}: role allocation failed: {exc}") from None
        active_idx = sorted(int(i) for i in alloc.active)
        cost = float(alloc.cost)
        if len(set(active_idx)) != cfg["k"] or not all(0 <= i < len(ids) for i in active_idx) \
                or not set(always_idx) <= set(active_idx) or not math.isfinite(cost):
            raise ContractError(f"{fn}: role allocation engine returned an invalid result "
                                f"(active {active_idx}, cost {cost}) for k = {cfg['k']}")
        active = [ids[i] for i in active_idx]
        passive = [nid for nid in ids if nid not in set(active)]
        assignment = {
            "tick": tick,
            "active": active,
            "passive": passive,
            # Rounded so that the stored decimal is short and identical on every peer.
            "cost": round(cost, 9),
            "inputs_hash": inputs_hash,
            "n": len(ids),
            "k": cfg["k"],
            "tx_id": stub.get_tx_id(),
            "tx_ts": list(stub.get_tx_timestamp()),
        }
        value = canonical_json(assignment)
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
