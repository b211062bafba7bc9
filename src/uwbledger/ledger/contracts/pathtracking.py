"""Chaincode ``pathtracking``: node ownership registry and position records.

State (keys are plain UTF-8, fixed-width numbers so lexicographic = numeric order):

- ``nodes`` -> ``{"nodes": {"<id>": "<MSP id>"}}``: which organisation owns each node.
- ``pos/<source>/<node:10>/<t_ms:15>`` -> one position record.
- ``latest/<source>/<node:10>`` -> the newest record of a node for a source.

A record is canonical JSON ``{"node", "source", "tick", "t_ms", "x_mm", "y_mm",
"z_mm", "quality_ppm", "msp", "tx_id", "tx_ts"}``: position in integer
millimetres in the relative UWB frame (node 1 at the origin, node 2 on +x, z
up), time in integer milliseconds from the client's data (the tick time),
quality in parts per million (0..1_000_000). ``tx_id``/``tx_ts`` are metadata
from the transaction header; the contract never reads a clock.

Functions (arguments are bytes; JSON arguments are UTF-8):

=====================  ==========================================  =====================
function               arguments                                   who
=====================  ==========================================  =====================
SetNodes               ``{"nodes": {"3": "Org1MSP", ...}}``         admin
GetNodes               --                                          anyone
RecordPositions        ``{"tick", "t_ms", "source", "positions":   client of the owners
                       [{"node","x_mm","y_mm","z_mm",
                       "quality_ppm"}]}``
GetLatest              node, source                                anyone
GetLatestAll           source                                      anyone
GetPath                node, source, t0_ms, t1_ms (inclusive)      anyone
GetLatestHistory       node, source                                anyone
=====================  ==========================================  =====================
"""

from __future__ import annotations

import json
import re
from functools import lru_cache
from typing import Any, Sequence

from uwbledger.ledger.api import PATH_TRACKING, ChaincodeStub, ContractError
from uwbledger.ledger.contracts._common import (
    ContractBase,
    MAX_INT,
    ROLE_ADMIN,
    ROLE_CLIENT,
    canonical_json,
    check_args,
    check_int,
    check_keys,
    check_msp_id,
    json_str,
    parse_int_arg,
    parse_json,
    require_role,
)

SOURCES = ("uwb", "reference")
MAX_NODE_ID = 10**6
MAX_POSITIONS_PER_TX = 256
MAX_NODES = 4096
#: |coordinate| limit, millimetres (100 km): anything larger is a unit error.
MAX_ABS_MM = 10**8
MAX_T_MS = MAX_INT
MAX_PATH_RECORDS = 20000
NODES_KEY = "nodes"
_NODE_KEY_RE = re.compile(r"[1-9][0-9]{0,6}")
_POSITION_FIELDS = frozenset({"node", "x_mm", "y_mm", "z_mm", "quality_ppm"})


def pos_key(source: str, node: int, t_ms: int) -> str:
    return f"pos/{source}/{node:010d}/{t_ms:015d}"


def latest_key(source: str, node: int) -> str:
    return f"latest/{source}/{node:010d}"


def _source(function: str, raw: Any) -> str:
    s = raw.decode("utf-8", "replace") if isinstance(raw, (bytes, bytearray)) else raw
    if s not in SOURCES:
        raise ContractError(f"{function}: source must be one of {list(SOURCES)}, got {s!r}")
    return s


@lru_cache(maxsize=16)
def _decode_nodes(raw: bytes) -> tuple[tuple[int, str], ...]:
    # Pure function of the stored bytes, memoised (immutable result): the
    # registry is read by every transaction and changes rarely.
    return tuple((int(k), v) for k, v in json.loads(raw)["nodes"].items())


def read_nodes(stub: ChaincodeStub) -> dict[int, str]:
    """The node registry as ``{node id: owner MSP id}`` (empty if never set)."""
    raw = stub.get_state(NODES_KEY)
    if raw is None:
        return {}
    return dict(_decode_nodes(bytes(raw)))


# Memos of two pure functions of a stored record's bytes, read by every endorsing
# peer for every node of every tick: json.loads(raw)["t_ms"] and the canonical JSON
# text canonical_json(json.loads(raw)). RecordPositions seeds both for the bytes it
# writes (they are canonical JSON of a record with that t_ms: _encode equals
# canonical_json, tested), so reading them back parses nothing. Bounded; a miss
# computes the function.
_MEMO_LIMIT = 8192
_T_MS: dict[bytes, Any] = {}
_CANON: dict[bytes, str] = {}


def _remember(memo: dict[bytes, Any], raw: bytes, value: Any) -> None:
    if len(memo) >= _MEMO_LIMIT:
        memo.clear()
    memo[raw] = value


def _record_t_ms(raw: bytes) -> Any:
    value = _T_MS.get(raw)
    if value is None:
        value = json.loads(raw)["t_ms"]
        _remember(_T_MS, raw, value)
    return value


def _canonical_record(raw: bytes) -> str:
    """``canonical_json(json.loads(raw))`` as text, memoised (pure function of the stored bytes)."""
    text = _CANON.get(raw)
    if text is None:
        text = canonical_json(json.loads(raw)).decode("ascii")
        _remember(_CANON, raw, text)
    return text


def encode_record(rec: dict[str, Any]) -> bytes:
    """``canonical_json(rec)`` for a position record, formatted directly.

    The record layout is fixed (sorted keys; integers; strings escaped as
    ``json.dumps`` does), so formatting it directly gives byte-identical output
    at a fraction of the cost of the generic encoder, on the hot path that every
    endorsing peer runs for every node of every tick. ``tests/ledger`` checks
    equality with :func:`canonical_json` on generated records.
    """
    s, ns = rec["tx_ts"]
    return _encode(json_str(rec["msp"]), rec["node"], rec["quality_ppm"], json_str(rec["source"]), rec["t_ms"],
                   rec["tick"], json_str(rec["tx_id"]), s, ns, rec["x_mm"], rec["y_mm"], rec["z_mm"])


def _encode(msp_js: str, node: int, q: int, source_js: str, t_ms: int, tick: int, tx_js: str, s: int, ns: int,
            x: int, y: int, z: int) -> bytes:
    # keys in sorted order; the *_js arguments are already JSON strings
    return (f'{{"msp":{msp_js},"node":{node:d},"quality_ppm":{q:d},"source":{source_js},"t_ms":{t_ms:d},'
            f'"tick":{tick:d},"tx_id":{tx_js},"tx_ts":[{s:d},{ns:d}],"x_mm":{x:d},"y_mm":{y:d},'
            f'"z_mm":{z:d}}}').encode("ascii")


class PathTrackingContract(ContractBase):
    """Positions of the nodes per tick, and which organisation owns each node."""

    name = PATH_TRACKING

    # -- registry -------------------------------------------------------
    def _fn_SetNodes(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 1)
        msp = require_role(stub, fn, (ROLE_ADMIN,))
        body = check_keys(fn, "argument", parse_json(fn, "argument", args[0]), {"nodes"})
        new = body["nodes"]
        if not isinstance(new, dict) or not new:
            raise ContractError(f"{fn}: 'nodes' must be a non-empty object {{node id: MSP id}}")
        current = read_nodes(stub)
        merged = dict(current)
        for key, owner in new.items():
            if not isinstance(key, str) or not _NODE_KEY_RE.fullmatch(key):
                raise ContractError(f"{fn}: node id {key!r} must be a positive decimal integer")
            node = check_int(fn, "node id", int(key), 1, MAX_NODE_ID)
            check_msp_id(fn, f"owner of node {node}", owner)
            if node in current and current[node] != owner and current[node] != msp:
                raise ContractError(
                    f"{fn}: node {node} is owned by {current[node]}; only an admin of {current[node]} "
                    f"may reassign it (caller is {msp})")
            merged[node] = owner
        if len(merged) > MAX_NODES:
            raise ContractError(f"{fn}: {len(merged)} nodes exceed the limit of {MAX_NODES}")
        value = canonical_json({"nodes": {str(k): merged[k] for k in sorted(merged)}})
        stub.put_state(NODES_KEY, value)
        return value

    def _fn_GetNodes(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 0)
        nodes = read_nodes(stub)
        return canonical_json({"nodes": {str(k): nodes[k] for k in sorted(nodes)}})

    # -- records --------------------------------------------------------
    def _fn_RecordPositions(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 1)
        msp = require_role(stub, fn, (ROLE_CLIENT,))
        body = check_keys(fn, "argument", parse_json(fn, "argument", args[0]),
                          {"tick", "t_ms", "source", "positions"})
        tick = check_int(fn, "tick", body["tick"], 0, MAX_INT)
        t_ms = check_int(fn, "t_ms", body["t_ms"], 0, MAX_T_MS)
        source = _source(fn, body["source"])
        positions = body["positions"]
        if not isinstance(positions, list) or not positions:
            raise ContractError(f"{fn}: 'positions' must be a non-empty list")
        if len(positions) > MAX_POSITIONS_PER_TX:
            raise ContractError(f"{fn}: {len(positions)} positions exceed the limit of {MAX_POSITIONS_PER_TX}")
        nodes = read_nodes(stub)
        if not nodes:
            raise ContractError(f"{fn}: no nodes are registered (an admin must call SetNodes first)")
        seen: set[int] = set()
        records: list[tuple[int, int, int, int, int]] = []
        lim = MAX_ABS_MM
        for i, p in enumerate(positions):
            # Each check's fast path inline (valid values pass untouched); the named
            # check functions raise the same errors, in the same order, otherwise.
            if type(p) is not dict or p.keys() != _POSITION_FIELDS:
                check_keys(fn, f"positions[{i}]", p, set(_POSITION_FIELDS))
            node = p["node"]
            if type(node) is not int or not 1 <= node <= MAX_NODE_ID:
                node = check_int(fn, f"positions[{i}].node", node, 1, MAX_NODE_ID)
            if node not in nodes:
                raise ContractError(f"{fn}: positions[{i}]: unknown node {node} (registered: {sorted(nodes)})")
            if node in seen:
                raise ContractError(f"{fn}: positions[{i}]: node {node} appears twice")
            seen.add(node)
            if nodes[node] != msp:
                raise ContractError(
                    f"{fn}: access denied: node {node} is owned by {nodes[node]}, caller is {msp}")
            x, y, z, q = p["x_mm"], p["y_mm"], p["z_mm"], p["quality_ppm"]
            if type(x) is not int or not -lim <= x <= lim:
                x = check_int(fn, f"positions[{i}].x_mm", x, -lim, lim)
            if type(y) is not int or not -lim <= y <= lim:
                y = check_int(fn, f"positions[{i}].y_mm", y, -lim, lim)
            if type(z) is not int or not -lim <= z <= lim:
                z = check_int(fn, f"positions[{i}].z_mm", z, -lim, lim)
            if type(q) is not int or not 0 <= q <= 1_000_000:
                q = check_int(fn, f"positions[{i}].quality_ppm", q, 0, 1_000_000)
            records.append((node, x, y, z, q))
        # Monotonic time per node and source: check every node before writing anything.
        for node, *_ in records:
            prev = stub.get_state(latest_key(source, node))
            if prev is not None:
                prev_t = _record_t_ms(bytes(prev))
                if t_ms <= prev_t:
                    raise ContractError(
                        f"{fn}: node {node} ({source}): t_ms = {t_ms} is not later than its latest record "
                        f"t_ms = {prev_t}")
        tx_id = stub.get_tx_id()
        s, ns = stub.get_tx_timestamp()
        msp_js, source_js, tx_js = json_str(msp), json_str(source), json_str(tx_id)
        for node, x, y, z, q in sorted(records):
            value = _encode(msp_js, node, q, source_js, t_ms, tick, tx_js, s, ns, x, y, z)
            _remember(_T_MS, value, t_ms)
            _remember(_CANON, value, value.decode("ascii"))
            stub.put_state(pos_key(source, node, t_ms), value)
            stub.put_state(latest_key(source, node), value)
        # == canonical_json({"tick", "t_ms", "source", "nodes": sorted}) (keys in sorted order)
        return (f'{{"nodes":[{",".join(map(str, sorted(seen)))}],"source":{json_str(source)},'
                f'"t_ms":{t_ms:d},"tick":{tick:d}}}').encode("ascii")

    def _node_arg(self, stub: ChaincodeStub, fn: str, raw: bytes) -> int:
        node = parse_int_arg(fn, "node", raw, 1, MAX_NODE_ID)
        if node not in read_nodes(stub):
            raise ContractError(f"{fn}: unknown node {node}")
        return node

    def _fn_GetLatest(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 2)
        node = self._node_arg(stub, fn, args[0])
        source = _source(fn, args[1])
        value = stub.get_state(latest_key(source, node))
        if value is None:
            raise ContractError(f"{fn}: no {source} position recorded for node {node}")
        return value

    def _fn_GetLatestAll(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        """``{"source", "positions": [record or null, ...]}`` for every registered node, by node id."""
        check_args(fn, args, 1)
        source = _source(fn, args[0])
        # Byte-identical to canonical_json({"source": source, "positions": [{"node": id,
        # "record": json.loads(value) or None}, ...]}) (sorted keys: "positions" <
        # "source", "node" < "record"), assembled from memoised canonical records;
        # tests/ledger/test_contracts.py checks the equality.
        parts = []
        for node in sorted(read_nodes(stub)):
            value = stub.get_state(latest_key(source, node))
            rec = "null" if value is None else _canonical_record(bytes(value))
            parts.append(f'{{"node":{node:d},"record":{rec}}}')
        return f'{{"positions":[{",".join(parts)}],"source":{json.dumps(source)}}}'.encode("ascii")

    def _fn_GetPath(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 4)
        node = self._node_arg(stub, fn, args[0])
        source = _source(fn, args[1])
        t0 = parse_int_arg(fn, "t0_ms", args[2], 0, MAX_T_MS)
        t1 = parse_int_arg(fn, "t1_ms", args[3], 0, MAX_T_MS)
        if t1 < t0:
            raise ContractError(f"{fn}: t1_ms = {t1} is before t0_ms = {t0}")
        records = []
        for _, value in stub.get_state_by_range(pos_key(source, node, t0), pos_key(source, node, t1 + 1)):
            records.append(json.loads(value))
            if len(records) > MAX_PATH_RECORDS:
                raise ContractError(f"{fn}: more than {MAX_PATH_RECORDS} records in range; narrow it")
        return canonical_json({"node": node, "source": source, "records": records})

    def _fn_GetLatestHistory(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 2)
        node = self._node_arg(stub, fn, args[0])
        source = _source(fn, args[1])
        entries = [
            {"tx_id": h.tx_id, "timestamp": list(h.timestamp),
             "value": None if h.is_delete else json.loads(h.value)}
            for h in stub.get_history_for_key(latest_key(source, node))
        ]
        return canonical_json({"node": node, "source": source, "history": entries})
