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
from types import MappingProxyType
from typing import Any, Mapping, Sequence

from uwbledger.ledger.api import PATH_TRACKING, ChaincodeStub, ContractError
from uwbledger.ledger.contracts._common import (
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
from uwbledger.ledger.contracts._governance import GovernedContract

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
def _decode_nodes(raw: bytes) -> Mapping[int, str]:
    # A pure function of the stored bytes (the key is those exact bytes, read through
    # the stub in the calling transaction, so a changed registry is a different key),
    # memoised with an immutable result: the registry is read by every transaction of
    # every endorser and changes only with SetNodes. Iterates in ascending node id order.
    return MappingProxyType(dict(sorted((int(k), v) for k, v in json.loads(raw)["nodes"].items())))


def _registry(stub: ChaincodeStub) -> Mapping[int, str]:
    """The node registry ``{node id: owner MSP id}``, read-only, in ascending node id order (empty if never set)."""
    raw = stub.get_state(NODES_KEY)
    if raw is None:
        return _NO_NODES
    return _decode_nodes(raw if type(raw) is bytes else bytes(raw))


_NO_NODES: Mapping[int, str] = MappingProxyType({})


def read_nodes(stub: ChaincodeStub) -> dict[int, str]:
    """The node registry as ``{node id: owner MSP id}`` (empty if never set)."""
    return dict(_registry(stub))


# -- the RecordPositions argument, parsed and range-checked in one pass ---------------
# The json module cannot tell "this is canonical JSON of this shape, every value in
# range" other than by decoding, re-encoding and comparing, then checking each field:
# most of a RecordPositions execution. One compiled regular expression of the single
# layout the clients send (client.encode_positions), whose integer patterns accept
# exactly the ranges the checks allow, does it in one pass over the bytes. Input that
# does not match -- any other layout, key order, spacing, type or range -- goes through
# parse_json and the per-field checks, which raise the errors they always raised.
# tests/ledger/test_contracts.py checks the two paths agree on generated payloads.
# Kept because the budget needs it (benchmarks/contract_exec.py, goal RecordPositions <= 20 us
# per endorser): on 2026-12-18 14:44 UTC (2 cores, load 17-24), with this path 10.9-17.5 us for one
# position and 19.3-25.9 us for three; with only the json + per-field path 24.3-30.9 us and
# 48.6-63.2 us (same runs, baselines json.dumps of a record 4.6-8.1 us).

#: 0 .. MAX_INT (= 10**15 - 1), written as json.dumps writes an int (no leading zero)
_R_TIME = rb"(?:0|[1-9][0-9]{0,14})"
#: 1 .. MAX_NODE_ID (= 10**6)
_R_NODE = rb"(?:[1-9][0-9]{0,5}|1000000)"
#: 0 .. 1_000_000 (quality, parts per million)
_R_PPM = rb"(?:[0-9]|[1-9][0-9]{1,5}|1000000)"
#: -MAX_ABS_MM .. MAX_ABS_MM (= 10**8), no "-0"
_R_MM = rb"(?:0|-?(?:[1-9][0-9]{0,7}|100000000))"
_R_ITEM = (rb'\{"node":' + _R_NODE + rb',"quality_ppm":' + _R_PPM + rb',"x_mm":' + _R_MM + rb',"y_mm":' + _R_MM
           + rb',"z_mm":' + _R_MM + rb'\}')
_PAYLOAD_RE = re.compile(rb'\{"positions":\[\{"node":(' + _R_NODE + rb'),"quality_ppm":(' + _R_PPM + rb'),"x_mm":('
                         + _R_MM + rb'),"y_mm":(' + _R_MM + rb'),"z_mm":(' + _R_MM + rb')\}((?:,' + _R_ITEM + rb'){0,'
                         + b"%d" % (MAX_POSITIONS_PER_TX - 1) + rb'})\],"source":"(uwb|reference)","t_ms":(' + _R_TIME
                         + rb'),"tick":(' + _R_TIME + rb')\}')
#: the fields of one item of a matched payload (search anchored by its literal head)
_ITEM_RE = re.compile(rb'\{"node":([0-9]+),"quality_ppm":([0-9]+),"x_mm":(-?[0-9]+),"y_mm":(-?[0-9]+),'
                      rb'"z_mm":(-?[0-9]+)\}')
if (MAX_INT, MAX_T_MS, MAX_NODE_ID, MAX_ABS_MM) != (10**15 - 1, 10**15 - 1, 10**6, 10**8):  # pragma: no cover
    raise ImportError("pathtracking: the payload patterns encode other limits than the constants; update both")


def _parse_payload(raw: bytes) -> tuple[int, int, str, list[tuple[int, bytes, bytes, bytes, bytes]]] | None:
    """``(tick, t_ms, source, [(node, quality_ppm, x_mm, y_mm, z_mm), ...])`` of a canonical
    RecordPositions argument whose every field is an integer within its limits, or None for
    any other input (valid or not). The node id is an int, the other fields stay the
    canonical decimal bytes they are stored as."""
    m = _PAYLOAD_RE.fullmatch(raw)
    if m is None:
        return None
    n, q, x, y, z, more, source, t_ms, tick = m.groups()  # the first item captured, the others in `more`
    items = [(int(n), q, x, y, z)]
    if more:
        items.extend([(int(n), q, x, y, z) for n, q, x, y, z in _ITEM_RE.findall(more)])
    return int(tick), int(t_ms), source.decode("ascii"), items


#: the head of a stored record as RecordPositions writes it, up to its t_ms (msp and
#: source without escapes, so the first '"t_ms":' is the key, not inside a string).
_RECORD_T_MS_RE = re.compile(rb'\{"msp":"[^"\\]*","node":[0-9]+,"quality_ppm":[0-9]+,"source":"[a-z]+",'
                             rb'"t_ms":(0|[1-9][0-9]{0,15}),"tick":')


def record_t_ms(raw: bytes) -> Any:
    """``json.loads(raw)["t_ms"]`` of a stored position record.

    Records this contract writes are read with one anchored match of their head;
    anything else is decoded in full. ``tests/ledger`` checks both agree.
    """
    m = _RECORD_T_MS_RE.match(raw)
    if m is not None:
        return int(m[1])
    return json.loads(raw)["t_ms"]


def encode_record(rec: dict[str, Any]) -> bytes:
    """``canonical_json(rec)`` for a position record, formatted directly.

    The record layout is fixed (sorted keys; integers; strings escaped as
    ``json.dumps`` does), so formatting it directly gives byte-identical output
    at a fraction of the cost of the generic encoder, on the hot path that every
    endorsing peer runs for every node of every tick. ``tests/ledger`` checks
    equality with :func:`canonical_json` on generated records.
    """
    s, ns = rec["tx_ts"]
    ints = (rec["node"], rec["quality_ppm"], rec["t_ms"], rec["tick"], s, ns, rec["x_mm"], rec["y_mm"], rec["z_mm"])
    if any(type(v) is not int for v in ints):  # %d would print a bool as 1, a float truncated
        raise TypeError(f"record fields must be plain integers: {ints!r}")
    node, q, t_ms, tick, s, ns, x, y, z = (b"%d" % v for v in ints)
    return _RECORD_FMT % (json_str(rec["msp"]).encode("ascii"), node, q, json_str(rec["source"]).encode("ascii"),
                          t_ms, tick, json_str(rec["tx_id"]).encode("ascii"), s, ns, x, y, z)


#: canonical_json of a record, keys in sorted order; every argument is bytes: a JSON
#: string (msp, source, tx_id) or the decimal digits json.dumps writes for an int. One
#: bytes %-format is the cheapest way CPython has to build it.
_RECORD_FMT = (b'{"msp":%s,"node":%s,"quality_ppm":%s,"source":%s,"t_ms":%s,"tick":%s,"tx_id":%s,'
               b'"tx_ts":[%s,%s],"x_mm":%s,"y_mm":%s,"z_mm":%s}')
_SOURCE_JS = {src: json_str(src).encode("ascii") for src in SOURCES}


class PathTrackingContract(GovernedContract):
    """Positions of the nodes per tick, and which organisation owns each node."""

    name = PATH_TRACKING
    GOVERNED = ("SetNodes",)  # team-wide: direct only at deployment, then Propose/Approve (_governance.py)

    # -- registry -------------------------------------------------------
    def owners(self, stub: ChaincodeStub) -> Mapping[int, str]:
        return _registry(stub)

    def is_set(self, stub: ChaincodeStub, function: str) -> bool:
        return bool(_registry(stub))

    def _apply_SetNodes(self, stub: ChaincodeStub, fn: str, raw: bytes) -> bytes:
        """Merge ``{"nodes": {id: MSP id}}`` into the registry (new nodes added, owners replaced)."""
        body = check_keys(fn, "argument", parse_json(fn, "argument", raw), {"nodes"})
        new = body["nodes"]
        if not isinstance(new, dict) or not new:
            raise ContractError(f"{fn}: 'nodes' must be a non-empty object {{node id: MSP id}}")
        merged = dict(read_nodes(stub))
        for key, owner in new.items():
            if not isinstance(key, str) or not _NODE_KEY_RE.fullmatch(key):
                raise ContractError(f"{fn}: node id {key!r} must be a positive decimal integer")
            node = check_int(fn, "node id", int(key), 1, MAX_NODE_ID)
            check_msp_id(fn, f"owner of node {node}", owner)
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
        raw = args[0] if type(args[0]) is bytes else bytes(args[0])
        fast = _parse_payload(raw)
        if fast is not None:
            tick, t_ms, source, positions = fast  # in range, see _PAYLOAD_RE
        else:
            body = check_keys(fn, "argument", parse_json(fn, "argument", raw),
                              {"tick", "t_ms", "source", "positions"})
            tick = check_int(fn, "tick", body["tick"], 0, MAX_INT)
            t_ms = check_int(fn, "t_ms", body["t_ms"], 0, MAX_T_MS)
            source = _source(fn, body["source"])
            positions = body["positions"]
            if not isinstance(positions, list) or not positions:
                raise ContractError(f"{fn}: 'positions' must be a non-empty list")
        if len(positions) > MAX_POSITIONS_PER_TX:
            raise ContractError(f"{fn}: {len(positions)} positions exceed the limit of {MAX_POSITIONS_PER_TX}")
        nodes = _registry(stub)
        if not nodes:
            raise ContractError(f"{fn}: no nodes are registered (an admin must call SetNodes first)")
        seen: set[int] = set()
        # (node, quality_ppm, x_mm, y_mm, z_mm): node an int, the rest canonical decimal bytes
        records: list[tuple[int, bytes, bytes, bytes, bytes]] = []
        lim = MAX_ABS_MM
        for i, p in enumerate(positions):
            # The checks in a fixed order per item (the errors name the first failure);
            # a fast-parsed item has passed the type and range checks already.
            if fast is None:
                if type(p) is not dict or p.keys() != _POSITION_FIELDS:
                    check_keys(fn, f"positions[{i}]", p, set(_POSITION_FIELDS))
                node = p["node"]
                if type(node) is not int or not 1 <= node <= MAX_NODE_ID:
                    node = check_int(fn, f"positions[{i}].node", node, 1, MAX_NODE_ID)
            else:
                node = p[0]
            owner = nodes.get(node)
            if owner is None:
                raise ContractError(f"{fn}: positions[{i}]: unknown node {node} (registered: {sorted(nodes)})")
            if node in seen:
                raise ContractError(f"{fn}: positions[{i}]: node {node} appears twice")
            seen.add(node)
            if owner != msp:
                raise ContractError(f"{fn}: access denied: node {node} is owned by {owner}, caller is {msp}")
            if fast is None:
                x, y, z, q = p["x_mm"], p["y_mm"], p["z_mm"], p["quality_ppm"]
                if type(x) is not int or not -lim <= x <= lim:
                    x = check_int(fn, f"positions[{i}].x_mm", x, -lim, lim)
                if type(y) is not int or not -lim <= y <= lim:
                    y = check_int(fn, f"positions[{i}].y_mm", y, -lim, lim)
                if type(z) is not int or not -lim <= z <= lim:
                    z = check_int(fn, f"positions[{i}].z_mm", z, -lim, lim)
                if type(q) is not int or not 0 <= q <= 1_000_000:
                    q = check_int(fn, f"positions[{i}].quality_ppm", q, 0, 1_000_000)
                p = (node, b"%d" % q, b"%d" % x, b"%d" % y, b"%d" % z)
            records.append(p)
        # Monotonic time per node and source: check every node before writing anything.
        # Keys as latest_key / pos_key build them (node >= 1, t_ms >= 0: zfill == %0Nd).
        latest_prefix = "latest/" + source + "/"
        get_state, head_match = stub.get_state, _RECORD_T_MS_RE.match
        latest = []
        for p in records:
            key = latest_prefix + str(p[0]).zfill(10)
            latest.append(key)
            prev = get_state(key)
            if prev is not None:
                m = head_match(prev) if type(prev) is bytes else None
                prev_t = int(m[1]) if m is not None else record_t_ms(bytes(prev))  # == record_t_ms(prev)
                if t_ms <= prev_t:
                    raise ContractError(
                        f"{fn}: node {p[0]} ({source}): t_ms = {t_ms} is not later than its latest record "
                        f"t_ms = {prev_t}")
        s, ns = stub.get_tx_timestamp()
        if type(s) is not int or type(ns) is not int:
            raise ContractError(f"{fn}: transaction timestamp {(s, ns)!r} is not (seconds, nanos) integers")
        msp_js, source_js, tx_js = (json_str(msp).encode("ascii"), _SOURCE_JS[source],
                                    json_str(stub.get_tx_id()).encode("ascii"))
        t_b, tick_b, s_b, ns_b = b"%d" % t_ms, b"%d" % tick, b"%d" % s, b"%d" % ns
        pos_prefix, t_suffix = "pos/" + source + "/", "/" + str(t_ms).zfill(15)
        put_state = stub.put_state
        written = sorted(zip(records, latest)) if len(records) > 1 else list(zip(records, latest))  # by node
        for (node, q, x, y, z), key in written:
            value = _RECORD_FMT % (msp_js, b"%d" % node, q, source_js, t_b, tick_b, tx_js, s_b, ns_b, x, y, z)
            put_state(pos_prefix + key[-10:] + t_suffix, value)
            put_state(key, value)
        # == canonical_json({"tick", "t_ms", "source", "nodes": sorted}) (keys in sorted order)
        return b'{"nodes":[%s],"source":%s,"t_ms":%s,"tick":%s}' % (
            b",".join([b"%d" % r[0][0] for r in written]), source_js, t_b, tick_b)

    def _node_arg(self, stub: ChaincodeStub, fn: str, raw: bytes) -> int:
        node = parse_int_arg(fn, "node", raw, 1, MAX_NODE_ID)
        if node not in _registry(stub):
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
        # == canonical_json({"source": source, "positions": [{"node": id, "record":
        # json.loads(value) or None}, ...]}) (sorted keys: "positions" < "source", "node" <
        # "record"): the stored records are embedded as they are, since the only writer of
        # latest/ keys is RecordPositions and what it writes is canonical JSON (_RECORD_FMT ==
        # canonical_json, and canonical JSON decodes and re-encodes to itself); tests/ledger
        # checks the equality.
        get_state = stub.get_state
        prefix = "latest/" + source + "/"
        parts = []
        for node in _registry(stub):  # ascending node id
            value = get_state(prefix + str(node).zfill(10))  # == latest_key(source, node)
            parts.append(b'{"node":%d,"record":%s}' % (node, b"null" if value is None else value))
        return b'{"positions":[%s],"source":%s}' % (b",".join(parts), _SOURCE_JS[source])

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
