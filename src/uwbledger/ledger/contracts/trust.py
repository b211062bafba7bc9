"""Chaincode ``trust``: UWB range evidence and a consistency check of what the organisations record.

Each organisation records, in one transaction per tick, its nodes' positions
(forwarded unchanged to ``pathtracking:RecordPositions``, so the position
records and their rules are that contract's) and the UWB ranges its own nodes
measured in that tick (``RecordTick``). The check (``Assess``, run inside
``roleallocation:AllocateRoles`` when its configuration enables trust, or by
any member) tests each node's recorded position against the ranges that
*other* organisations' nodes measured to it, and each recorded range against
the reverse measurement, over a short window of ticks. A node contradicting at
least two other organisations in one tick is *flagged* (the evidence is kept);
after ``flags_to_suspect`` consecutive flagged ticks (or one flag in which two
organisations contradict it by ``strong_factor`` times the tolerance) it is *suspect*, which
role allocation honours by never making it active. It is cleared by
``clean_to_clear`` consecutive ticks in which at least two other organisations
tested it and none contradicted it, or by ``ApproveClear`` from the admins of a
majority of the node-owning organisations. docs/trust.md gives the threat
model and the reasons for the thresholds.

State (keys plain ASCII, fixed-width numbers, values canonical JSON):

- ``config`` -> the check's parameters (``SetConfig``; defaults :data:`DEFAULTS`), optionally
  ``offsets_mm`` ``{"<id>": c_i}``: the per-node range offsets of the team's calibration session
  (antenna delay plus half the common bias), used for a pair whose both ends have one; and
  ``frame_nodes``: the always-active nodes (a suspect among them does not bar its organisation
  as a witness; a suspect robot does).
- ``rng/<tick:15>/<msp>`` -> ``{"msp", "ranges": [[from, to, range_mm], ...], "t_ms", "tick"}``:
  the raw (not bias-corrected) range each listed ``from`` node (owned by ``msp``)
  measured to ``to`` during the tick, integer millimetres. Written once.
- ``ev/<tick:15>`` -> ``{"pairs": [[lo, hi, e_lo, e_hi], ...], "tick"}``: per node pair
  (``lo < hi``) the residual ``range - bias - |p_lo - p_hi|`` (mm) of the range
  recorded by ``lo``'s owner (``e_lo``) and by ``hi``'s owner (``e_hi``), ``null``
  if that side recorded none; positions are the tick's ``pathtracking`` records.
- ``status`` -> ``{"nodes": {"<id>": [consecutive flags, consecutive clean ticks, suspect since tick or -1]}}``
  (nodes with all-zero state omitted).
- ``suspects`` -> ``{"suspects": {"<id>": since tick}}``; its key history is the suspect history.
- ``flag/<node:10>/<tick:15>`` -> the evidence of one flag (which organisations, pairs, ticks, residual sums).
- ``approve/<node:10>`` -> admin approvals of clearing the node's current suspicion.
- ``log`` -> the latest suspect/clear event; its key history is the log.

Determinism: every endorser must compute identical bytes. All arithmetic is on
Python integers (millimetres, tick numbers): distances are ``math.isqrt`` of an
exact integer sum of squares (the floor of the true distance), window means are
compared as ``|sum| > tol * count`` without division, and every iteration runs
over sorted keys. Nothing depends on floating point, hash order, a clock or I/O.
"""

from __future__ import annotations

import json
import math
from fractions import Fraction
from functools import lru_cache
from types import MappingProxyType
from typing import Any, Iterator, Mapping, Sequence

from uwbledger.ledger.api import PATH_TRACKING, TRUST, ChaincodeStub, ContractError
from uwbledger.ledger.contracts._common import (
    MAX_INT,
    ROLE_ADMIN,
    ROLE_CLIENT,
    canonical_json,
    check_args,
    check_int,
    check_keys,
    parse_int_arg,
    parse_json,
    require_role,
)
from uwbledger.ledger.contracts._governance import GovernedContract
from uwbledger.ledger.contracts.pathtracking import MAX_NODE_ID

CONFIG_KEY = "config"
STATUS_KEY = "status"
SUSPECTS_KEY = "suspects"
LOG_KEY = "log"
#: Largest accepted range, mm (1 km: UWB reaches ~100 m; more is a unit error).
MAX_RANGE_MM = 10**6
MAX_RANGES_PER_TX = 2048
MAX_TDOA_PER_TX = 4096
#: fixed-point scale of the unit vectors of the TDoA test (1 = 2**20)
UNIT = 1 << 20
MAX_FLAG_RANGE = 10000
#: Largest accepted per-node range offset, mm (antenna delays are centimetres; 100 m is a unit error).
MAX_OFFSET_MM = 10**5

#: Parameters of the check (integers; mm and ticks), for the default radio model;
#: :func:`uwbledger.trust.check_config` derives them from a radio model. Reasons in
#: docs/trust.md: ``bias_mm`` the constant SS-TWR bias (RadioParams().tof_bias_m =
#: 0.377 m); ``pos_tol_mm`` the largest window-mean residual of an honest pair
#: (max(150 mm, 2 tof_sigma): 2.5x the worst honest window mean seen with the default
#: radio, 1.4x with the conservative one); ``rev_tol_mm`` the largest window-mean
#: difference of the two ends' records of one pair (honest: equal); ``window`` ticks
#: of evidence (1 s at 5 Hz), of which ``min_ticks`` must hold the pair; a node is
#: suspect after ``flags_to_suspect`` consecutive flagged ticks, or at once when two
#: organisations each contradict it by more than ``strong_factor`` times the tolerance
#: (honest window means stay below 40 mm against 150 mm once the calibration's offsets are
#: subtracted), and is cleared after ``clean_to_clear`` consecutive consistent ones (60 s at 5 Hz).
DEFAULTS: Mapping[str, int] = {"bias_mm": 377, "pos_tol_mm": 150, "rev_tol_mm": 150, "window": 5,
                               "min_ticks": 3, "flags_to_suspect": 3, "strong_factor": 3, "clean_to_clear": 300,
                               "tdoa_tol_mm": 75}
_LIMITS: Mapping[str, tuple[int, int]] = {"bias_mm": (-10**5, 10**5), "pos_tol_mm": (1, 10**6),
                                          "rev_tol_mm": (1, 10**6), "window": (1, 100), "min_ticks": (1, 100),
                                          "flags_to_suspect": (1, 10**6), "strong_factor": (1, 10**6),
                                          "clean_to_clear": (1, 10**9), "tdoa_tol_mm": (1, 10**6)}


def rng_key(tick: int, msp: str) -> str:
    return f"rng/{tick:015d}/{msp}"


def ev_key(tick: int) -> str:
    return f"ev/{tick:015d}"


def flag_key(node: int, tick: int) -> str:
    return f"flag/{node:010d}/{tick:015d}"


def approve_key(node: int) -> str:
    return f"approve/{node:010d}"


@lru_cache(maxsize=16)
def _owners(raw: bytes) -> Mapping[int, str]:
    # a pure function of the GetNodes bytes (memoised like pathtracking's registry), read-only
    return MappingProxyType({int(k): v for k, v in sorted(json.loads(raw)["nodes"].items(),
                                                          key=lambda kv: int(kv[0]))})


def _registry(stub: ChaincodeStub) -> Mapping[int, str]:
    return _owners(bytes(stub.invoke_chaincode(PATH_TRACKING, [b"GetNodes"])))


def _config(stub: ChaincodeStub) -> dict[str, int]:
    raw = stub.get_state(CONFIG_KEY)
    return dict(DEFAULTS) if raw is None else json.loads(raw)


def _parse_offsets(fn: str, raw: Any, owners: Mapping[int, str]) -> dict[str, int]:
    """``offsets_mm`` of SetConfig: ``{"<node id>": c_i mm}``, every key a registered node, canonical order."""
    if not isinstance(raw, dict):
        raise ContractError(f"{fn}: 'offsets_mm' must be an object {{node id: offset mm}}, got {raw!r}")
    out = {}
    for key in raw:
        if not (isinstance(key, str) and key.isdigit() and key == str(int(key)) and int(key) in owners):
            raise ContractError(f"{fn}: offsets_mm: {key!r} is not a registered node id")
        out[int(key)] = check_int(fn, f"offsets_mm[{key}]", raw[key], -MAX_OFFSET_MM, MAX_OFFSET_MM)
    return {str(k): out[k] for k in sorted(out)}


def _parse_frame(fn: str, raw: Any, owners: Mapping[int, str]) -> list[int]:
    """``frame_nodes`` of SetConfig: the always-active node ids (sorted, registered, no repeats)."""
    if not isinstance(raw, list):
        raise ContractError(f"{fn}: 'frame_nodes' must be a list of node ids, got {raw!r}")
    ids = [check_int(fn, f"frame_nodes[{n}]", v, 1, MAX_NODE_ID) for n, v in enumerate(raw)]
    for v in ids:
        if v not in owners:
            raise ContractError(f"{fn}: frame_nodes: {v} is not a registered node id")
    if len(set(ids)) != len(ids):
        raise ContractError(f"{fn}: frame_nodes: a node appears twice in {ids}")
    return sorted(ids)


def _rows(fn: str, field: str, rows: Any, columns: Sequence[str], limit: int, what: str
          ) -> Iterator[tuple[int, list[Any]]]:
    """Each row of ``rows`` as ``(n, row)``, checked as it comes: ``rows`` a list of at most ``limit``,
    each a list of ``len(columns)`` items (their values are the caller's to check)."""
    shape = f"[{', '.join(columns)}]"
    if not isinstance(rows, list):
        raise ContractError(f"{fn}: '{field}' must be a list of {shape}")
    if len(rows) > limit:
        raise ContractError(f"{fn}: {len(rows)} {what} exceed the limit of {limit}")
    for n, r in enumerate(rows):
        if not isinstance(r, list) or len(r) != len(columns):
            raise ContractError(f"{fn}: {field}[{n}] must be {shape}, got {r!r}")
        yield n, r


def _parse_ranges(fn: str, raw: bytes, owned: set[int], owners: Mapping[int, str]
                  ) -> tuple[int, int, list[list[int]], list[list[int]]]:
    """``(tick, t_ms, sorted [[from, to, mm], ...], sorted tdoa rows)`` of a RecordTick ranges argument, checked."""
    body = check_keys(fn, "ranges argument", parse_json(fn, "ranges argument", raw), {"tick", "t_ms", "ranges"},
                      {"tdoa"})
    tick = check_int(fn, "ranges.tick", body["tick"], 0, MAX_INT)
    t_ms = check_int(fn, "ranges.t_ms", body["t_ms"], 0, MAX_INT)
    out, seen = [], set()
    for n, r in _rows(fn, "ranges", body["ranges"], ("from", "to", "range_mm"), MAX_RANGES_PER_TX, "ranges"):
        a = check_int(fn, f"ranges[{n}] from", r[0], 1, MAX_NODE_ID)
        b = check_int(fn, f"ranges[{n}] to", r[1], 1, MAX_NODE_ID)
        mm = check_int(fn, f"ranges[{n}] range_mm", r[2], 0, MAX_RANGE_MM)
        if a not in owned:
            raise ContractError(f"{fn}: ranges[{n}]: node {a} is not one of the nodes whose positions this "
                                f"transaction records ({sorted(owned)})")
        if b not in owners:
            raise ContractError(f"{fn}: ranges[{n}]: unknown node {b}")
        if a == b:
            raise ContractError(f"{fn}: ranges[{n}]: a range from node {a} to itself")
        if (a, b) in seen:
            raise ContractError(f"{fn}: ranges[{n}]: range {a} -> {b} appears twice")
        seen.add((a, b))
        out.append([a, b, mm])
    out.sort()
    return tick, t_ms, out, _parse_tdoa(fn, body.get("tdoa", []), owned, owners)


def _parse_tdoa(fn: str, rows: Any, owned: set[int], owners: Mapping[int, str]) -> list[list[int]]:
    """``sorted [[listener, i, j, diff_mm], ...]`` of a RecordTick ``tdoa`` field, checked: each
    listener among the transaction's nodes, ``diff_mm`` its measured ``|p_l - p_j| - |p_l - p_i|``."""
    out, seen = [], set()
    for n, r in _rows(fn, "tdoa", rows, ("listener", "i", "j", "diff_mm"), MAX_TDOA_PER_TX, "tdoa rows"):
        ids = [check_int(fn, f"tdoa[{n}] {w}", r[k], 1, MAX_NODE_ID) for k, w in enumerate(("listener", "i", "j"))]
        mm = check_int(fn, f"tdoa[{n}] diff_mm", r[3], -MAX_RANGE_MM, MAX_RANGE_MM)
        if ids[0] not in owned:
            raise ContractError(f"{fn}: tdoa[{n}]: listener {ids[0]} is not one of the nodes whose positions "
                                f"this transaction records ({sorted(owned)})")
        for v in ids[1:]:
            if v not in owners:
                raise ContractError(f"{fn}: tdoa[{n}]: unknown node {v}")
        if len(set(ids)) != 3:
            raise ContractError(f"{fn}: tdoa[{n}]: listener, i and j must be three different nodes, got {ids}")
        if tuple(ids) in seen:
            raise ContractError(f"{fn}: tdoa[{n}]: {ids[0]} hearing {ids[1]} -> {ids[2]} appears twice")
        seen.add(tuple(ids))
        out.append([*ids, mm])
    out.sort()
    return out


def _positions_at(stub: ChaincodeStub, tick: int) -> dict[int, tuple[int, int, int]]:
    """``{node: (x_mm, y_mm, z_mm)}`` of the nodes whose latest uwb record is of ``tick``."""
    doc = json.loads(stub.invoke_chaincode(PATH_TRACKING, [b"GetLatestAll", b"uwb"]))
    out = {}
    for e in doc["positions"]:
        r = e["record"]
        if r is not None and r["tick"] == tick:
            out[int(e["node"])] = (r["x_mm"], r["y_mm"], r["z_mm"])
    return out


def _dist(p: Sequence[int], q: Sequence[int]) -> int:
    """Distance (mm, floor) between two integer mm points: ``isqrt`` of the exact squared distance."""
    return math.isqrt((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2)


def tick_residuals(ranges: Sequence[Sequence[int]], positions: Mapping[int, tuple[int, int, int]],
                   bias_mm: int, offsets_mm: Mapping[str, int] | None = None) -> list[list[Any]]:
    """``[[lo, hi, e_lo, e_hi], ...]`` sorted: residual (mm) of each directed range against the positions.

    ``ranges``: ``[from, to, range_mm]`` (all organisations of the tick); pairs
    without both positions are left out. The range's bias is ``c_a + c_b`` when
    ``offsets_mm`` (the calibration's per-node offsets, ``{"<id>": mm}``) holds
    both ends, else the constant ``bias_mm``. Integer-exact: ``isqrt`` of the
    integer squared distance.
    """
    offsets_mm = offsets_mm or {}
    pairs: dict[tuple[int, int], list[Any]] = {}
    for a, b, mm in ranges:
        pa, pb = positions.get(a), positions.get(b)
        if pa is None or pb is None:
            continue
        d = _dist(pa, pb)
        lo, hi = (a, b) if a < b else (b, a)
        row = pairs.setdefault((lo, hi), [lo, hi, None, None])
        ca, cb = offsets_mm.get(str(a)), offsets_mm.get(str(b))
        row[2 if a == lo else 3] = mm - (bias_mm if ca is None or cb is None else ca + cb) - d
    return [pairs[k] for k in sorted(pairs)]


def _unit(frm: Sequence[int], to: Sequence[int]) -> tuple[int, int] | None:
    """The horizontal unit vector from ``frm`` to ``to`` (mm points), scaled by :data:`UNIT` (floor); None if equal."""
    dx, dy = to[0] - frm[0], to[1] - frm[1]
    d = math.isqrt(dx * dx + dy * dy)
    return None if d == 0 else (dx * UNIT // d, dy * UNIT // d)


def lie_vectors(rows: Sequence[Sequence[Any]], positions: Mapping[int, tuple[int, int, int]],
                owners: Mapping[int, str]) -> dict[int, tuple[int, int]]:
    """``{node: (vx, vy)}`` mm: the shift of each node's recorded position that explains the residuals of the
    ranges other organisations' nodes measured to it (least squares, linearised: ``e_j = -u_ji . v``).

    ``rows``: the tick's ``ev`` pair rows. A node is left out unless its peers' directions span the
    plane (``det >= trace**2 / 40``: two peers at least ~18 degrees apart). Integer-exact."""
    acc: dict[int, list[int]] = {}  # node -> [a00, a01, a11, b0, b1]
    for lo, hi, e_lo, e_hi in rows:
        for i, j, e_j in ((lo, hi, e_hi), (hi, lo, e_lo)):
            if e_j is None or owners.get(i) is None or owners.get(i) == owners.get(j):
                continue
            u = _unit(positions[j], positions[i])
            if u is None:
                continue
            a = acc.setdefault(i, [0, 0, 0, 0, 0])
            a[0] += u[0] * u[0]
            a[1] += u[0] * u[1]
            a[2] += u[1] * u[1]
            a[3] -= u[0] * e_j
            a[4] -= u[1] * e_j
    out = {}
    for i in sorted(acc):
        a00, a01, a11, b0, b1 = acc[i]
        det = a00 * a11 - a01 * a01
        if det <= 0 or 40 * det < (a00 + a11) ** 2:
            continue
        out[i] = ((a11 * b0 - a01 * b1) * UNIT // det, (a00 * b1 - a01 * b0) * UNIT // det)
    return out


def _adj3(g: Sequence[Sequence[int]]) -> tuple[list[list[int]], int]:
    """Adjugate and determinant of a 3x3 integer matrix (``g^-1 = adj / det``), exact."""
    c = [[g[(r + 1) % 3][(k + 1) % 3] * g[(r + 2) % 3][(k + 2) % 3] - g[(r + 1) % 3][(k + 2) % 3] * g[(r + 2) % 3][(k + 1) % 3]
          for k in range(3)] for r in range(3)]  # cofactors
    return [[c[k][r] for k in range(3)] for r in range(3)], sum(g[0][k] * c[0][k] for k in range(3))


def tdoa_tests(tdoa: Sequence[Sequence[int]], positions: Mapping[int, tuple[int, int, int]],
               lies: Mapping[int, tuple[int, int]], owners: Mapping[int, str]) -> list[list[int]]:
    """``[[node, listener, s_obs, s_pred], ...]`` sorted: a listener's spare TDoA consistency against the
    hypothesis that ``node``'s recorded position is off by its lie vector (:func:`lie_vectors`).

    Per listener ``l`` with every pair of its anchors heard (at least 4 anchors): the row residuals
    ``diff - (|p_l - p_j| - |p_l - p_i|)`` give per anchor ``a`` the excess ``rho_a`` of its measured
    over its recorded distance (least squares over the pairs, up to a constant); its own position
    error and that constant are projected out (``P``: the complement of ``[1, w_x, w_y]``, ``w_a`` the
    unit vector from ``l`` to ``a``), so the listener's fix, which absorbed the lie, does not enter.
    The hypothesis predicts ``rho_a = g_a = -w_a . v_a``: ``s_pred = |g_a| sqrt(P_aa)``, and the
    observation along that prediction is ``s_obs = sign(g_a) (P rho)_a / sqrt(P_aa)`` (mm); they agree
    when ``a`` lies by ``v_a``. Only for anchors of another organisation than the listener's. Integer-exact
    (pair means floored to mm, the projection through the adjugate of ``X^T X``, square roots by ``isqrt``)."""
    by_l: dict[int, dict[tuple[int, int], list[int]]] = {}
    for l, i, j, mm in tdoa:
        pl, pi, pj = positions.get(l), positions.get(i), positions.get(j)
        if pl is None or pi is None or pj is None:
            continue
        r = mm - (_dist(pl, pj) - _dist(pl, pi))  # rho_j - rho_i
        key, sgn = ((i, j), 1) if i < j else ((j, i), -1)
        a = by_l.setdefault(l, {}).setdefault(key, [0, 0])
        a[0] += sgn * r
        a[1] += 1
    out = []
    for l in sorted(by_l):
        pairs = by_l[l]
        anchors = sorted({n for k in pairs for n in k})
        n = len(anchors)
        if n < 4 or len(pairs) != n * (n - 1) // 2:
            continue
        units = [_unit(positions[l], positions[a]) for a in anchors]
        if any(u is None for u in units):
            continue
        idx = {a: k for k, a in enumerate(anchors)}
        big = [0] * n  # n rho_a = sum_b (rho_a - rho_b), the complete graph's least squares (pair means, floor mm)
        for (a, b), (sm, cnt) in pairs.items():
            q = sm // cnt  # rho_b - rho_a
            big[idx[a]] -= q
            big[idx[b]] += q
        x = [(1, u[0], u[1]) for u in units]  # rows of X; w scaled by UNIT
        adj, det = _adj3([[sum(r[p] * r[q] for r in x) for q in range(3)] for p in range(3)])
        if det <= 0:
            continue
        xr = [sum(x[k][p] * big[k] for k in range(n)) for p in range(3)]
        beta = [sum(adj[p][q] * xr[q] for q in range(3)) for p in range(3)]  # det n (X^T X)^-1 X^T rho
        for a in anchors:
            v = lies.get(a)
            if v is None or owners.get(a) is None or owners.get(a) == owners.get(l):
                continue
            k = idx[a]
            ax = [sum(adj[p][q] * x[k][q] for q in range(3)) for p in range(3)]
            paa_det = det - sum(x[k][p] * ax[p] for p in range(3))  # det (P e_a)_a
            ya_detn = big[k] * det - sum(x[k][p] * beta[p] for p in range(3))  # det n (P rho)_a
            if paa_det <= 0:
                continue
            root = math.isqrt(paa_det * UNIT * UNIT // det)  # UNIT sqrt(P_aa), floor
            if root == 0:
                continue
            ga = -(units[k][0] * v[0] + units[k][1] * v[1]) // UNIT
            sgn = 1 if ga >= 0 else -1
            out.append([a, l, (sgn * ya_detn * UNIT) // (det * n * root), abs(ga) * root // UNIT])
    out.sort()
    return out


def judge(window: Sequence[Sequence[Sequence[Any]]], owners: Mapping[int, str], cfg: Mapping[str, Any],
          tdoa_window: Sequence[Sequence[Sequence[int]]] | None = None) -> dict[int, dict[str, Any]]:
    """Per node of the window's last tick: which other organisations tested it and which contradict it.

    ``window``: the ``ev`` pair rows of consecutive ticks, oldest first. For a node
    ``i`` and a peer ``j`` of another organisation ``o``, over the ticks holding the pair:
    ``o``'s range to ``i`` against the recorded positions (sum of ``e_j``) and ``i``'s
    range against ``o``'s reverse measurement (sum of ``e_i - e_j``). ``o`` contradicts
    ``i`` if either window mean exceeds its tolerance on at least ``min_ticks`` ticks
    of evidence; ``o`` tested ``i`` if the pair has that much evidence at all.
    ``tdoa_window``: the ``ev`` TDoA rows of the same ticks (:func:`tdoa_tests`, :func:`_judge_tdoa`).
    Returns ``{node: {"tested": [msp], "contra": [msp], "pairs": [evidence]}}``.
    """
    acc: dict[tuple[int, int], list[Any]] = {}  # (i, j) -> [pos_sum, pos_n, rev_sum, rev_n, ticks]
    for t, rows in enumerate(window):
        for lo, hi, e_lo, e_hi in rows:
            for i, j, e_i, e_j in ((lo, hi, e_lo, e_hi), (hi, lo, e_hi, e_lo)):
                a = acc.setdefault((i, j), [0, 0, 0, 0, []])
                if e_j is not None:
                    a[0] += e_j
                    a[1] += 1
                if e_i is not None and e_j is not None:
                    a[2] += e_i - e_j
                    a[3] += 1
                a[4].append(t)
    current = {i for lo, hi, _, _ in (window[-1] if window else ()) for i in (lo, hi)}
    need, ptol, rtol = cfg["min_ticks"], cfg["pos_tol_mm"], cfg["rev_tol_mm"]
    frame = set(cfg.get("frame_nodes", ()))
    out: dict[int, dict[str, Any]] = {}
    for (i, j) in sorted(acc):
        oi, oj = owners.get(i), owners.get(j)
        if i not in current or oi is None or oj is None or oi == oj:
            continue
        ps, pn, rs, rn, ticks = acc[(i, j)]
        if max(pn, rn) < need:
            continue
        # a frame node's recorded position defines the frame: a range that disagrees with it indicts
        # the other end, so it is tested by the reverse measurement only
        bad = (pn >= need and abs(ps) > ptol * pn and i not in frame) or (rn >= need and abs(rs) > rtol * rn)
        node = out.setdefault(i, {"tested": set(), "contra": set(), "pairs": []})
        node["tested"].add(oj)
        if bad:
            node["contra"].add(oj)
            node["pairs"].append({"peer": j, "org": oj, "ticks": len(ticks), "pos_sum_mm": ps, "pos_n": pn,
                                  "rev_sum_mm": rs, "rev_n": rn})
    _judge_tdoa(tdoa_window or (), owners, cfg, current, out)
    for v in out.values():
        v["tested"], v["contra"] = sorted(v["tested"]), sorted(v["contra"])
    return out


def _judge_tdoa(window: Sequence[Sequence[Sequence[int]]], owners: Mapping[int, str], cfg: Mapping[str, Any],
                current: set[int], out: dict[int, dict[str, Any]]) -> None:
    """Add the listeners' organisations that confirm a node's lie (:func:`tdoa_tests`) to ``out``'s contra.

    Over the window, per node ``i`` and listener ``l`` (another organisation's) with at least
    ``min_ticks`` ticks: the means of ``s_obs`` and ``s_pred``. The hypothesis "``i``'s record is off by
    its lie vector" holds if at *every* such listener the observation is within half of the prediction,
    or within ``tdoa_tol_mm / 2`` of it when the prediction is small (one spare consistency per listener
    cannot tell which anchor lies; all listeners together can). Then each listener's organisation
    whose mean prediction exceeds ``tdoa_tol_mm`` contradicts ``i`` -- if ``i``'s hypothesis explains
    the listeners best among the window's nodes, and another organisation's ranges contradict ``i``
    already (a listener corroborates, it never makes a flag alone)."""
    acc: dict[tuple[int, int], list[int]] = {}  # (node, listener) -> [obs sum, pred sum, n]
    for rows in window:
        for i, l, so, sp in rows:
            a = acc.setdefault((i, l), [0, 0, 0])
            a[0] += so
            a[1] += sp
            a[2] += 1
    need, tol = cfg["min_ticks"], cfg.get("tdoa_tol_mm", DEFAULTS["tdoa_tol_mm"])
    frame = set(cfg.get("frame_nodes", ()))
    per_node: dict[int, list[tuple[int, int, int, int]]] = {}
    for (i, l) in sorted(acc):
        so, sp, n = acc[(i, l)]
        oi, ol = owners.get(i), owners.get(l)
        if oi is not None and ol is not None and oi != ol and n >= need:
            per_node.setdefault(i, []).append((l, so, sp, n))
    held = {}  # node -> mean squared mismatch of the window means over its listeners, mm^2
    for i in sorted(per_node):
        rows = per_node[i]
        if any(2 * abs(so - sp) > max(sp, tol * n) for _, so, sp, n in rows):
            continue  # some listener hears something else than this node's lie would give
        if any(sp > tol * n for _, _, sp, n in rows):
            held[i] = sum(Fraction(so - sp, n) ** 2 for _, so, sp, n in rows) / len(rows)
    if not held:
        return
    # a neighbour of a liar can fit its own hypothesis passably (the pair's range sees "it moved the
    # other way"): only the hypothesis that explains the listeners best is confirmed
    best = min(held.values())
    for i in sorted(held):
        if held[i] != best or i not in current or i in frame or not out.get(i, {}).get("contra"):
            continue  # a listener only corroborates another organisation's contradiction from ranges
        for l, so, sp, n in per_node[i]:
            if sp > tol * n:
                node = out.setdefault(i, {"tested": set(), "contra": set(), "pairs": []})
                node["contra"].add(owners[l])
                node["pairs"].append({"listener": l, "org": owners[l], "ticks": n, "spare_obs_sum_mm": so,
                                      "spare_pred_sum_mm": sp})


def _strong_orgs(pairs: Sequence[Mapping[str, Any]], contra: Sequence[str], cfg: Mapping[str, int]) -> list[str]:
    """The organisations of ``contra`` with a pair whose window mean exceeds ``strong_factor`` x its tolerance."""
    f, need = cfg.get("strong_factor", DEFAULTS["strong_factor"]), cfg["min_ticks"]
    out = set()
    for p in pairs:
        if "listener" in p:  # a listener's confirmation is never strong on its own
            continue
        pos = p["pos_n"] >= need and abs(p["pos_sum_mm"]) > f * cfg["pos_tol_mm"] * p["pos_n"]
        rev = p["rev_n"] >= need and abs(p["rev_sum_mm"]) > f * cfg["rev_tol_mm"] * p["rev_n"]
        if p["org"] in contra and (pos or rev):
            out.add(p["org"])
    return sorted(out)


def _explain_away(verdicts: Mapping[int, Mapping[str, Any]], contras: Mapping[int, Sequence[str]],
                  owners: Mapping[int, str]) -> tuple[set[int], dict[int, list[int]]]:
    """The nodes of this tick's flags that stand, and per standing node the neighbours it outweighs.

    A pair's position residual indicts both ends alike, so a node whose record was estimated from a
    liar's ranges (or anchors) is contradicted too. When two flagged nodes contradict each other (each
    is contradicted by the other's organisation through their pair), the one contradicted by fewer
    organisations is not flagged, and on a tie neither is: the evidence does not say which of the two
    it is. Two colluders are consistent with each other, so they cannot use this against a third."""
    flagged = {n for n in contras if len(contras[n]) >= 2}
    peers = {n: {p["peer"] for p in verdicts[n]["pairs"] if "peer" in p and p["org"] in contras[n]} for n in flagged}
    kept, outweighs = set(), {}
    for n in sorted(flagged):
        mutual = sorted(j for j in peers[n] if j in flagged and n in peers[j] and owners.get(j) != owners.get(n))
        if all(len(contras[j]) < len(contras[n]) for j in mutual):
            kept.add(n)
            if mutual:
                outweighs[n] = mutual
    return kept, outweighs


class TrustContract(GovernedContract):
    """Range evidence per organisation and tick, the consistency check, and the suspects."""

    name = TRUST
    GOVERNED = ("SetConfig",)  # team-wide: only by Propose/Approve (_governance.py)

    # -- configuration ----------------------------------------------------
    def is_set(self, stub: ChaincodeStub, function: str) -> bool:
        return True  # the defaults apply from the start: every change is a team decision

    def _apply_SetConfig(self, stub: ChaincodeStub, fn: str, raw: bytes) -> bytes:
        body = check_keys(fn, "argument", parse_json(fn, "argument", raw), set(),
                          {*DEFAULTS, "offsets_mm", "frame_nodes"})
        cfg = _config(stub)
        for key in sorted(body):
            if key == "offsets_mm":
                cfg[key] = _parse_offsets(fn, body[key], _registry(stub))
                continue
            if key == "frame_nodes":
                cfg[key] = _parse_frame(fn, body[key], _registry(stub))
                continue
            lo, hi = _LIMITS[key]
            cfg[key] = check_int(fn, key, body[key], lo, hi)
        if cfg["min_ticks"] > cfg["window"]:
            raise ContractError(f"{fn}: min_ticks = {cfg['min_ticks']} exceeds window = {cfg['window']}")
        value = canonical_json(cfg)
        stub.put_state(CONFIG_KEY, value)
        return value

    def _fn_GetConfig(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 0)
        return canonical_json(_config(stub))

    # -- evidence -----------------------------------------------------------
    def _fn_RecordTick(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        """``RecordTick(positions, ranges)``: ``positions`` is a RecordPositions argument
        (source ``uwb``), ``ranges`` ``{"tick", "t_ms", "ranges": [[from, to, range_mm], ...]}``
        of the same tick, every ``from`` among the positions' nodes (so owned by the caller)."""
        check_args(fn, args, 2)
        msp = require_role(stub, fn, (ROLE_CLIENT,))
        rec = json.loads(stub.invoke_chaincode(PATH_TRACKING, [b"RecordPositions", bytes(args[0])]))
        if rec["source"] != "uwb":
            raise ContractError(f"{fn}: positions must be of source 'uwb', got {rec['source']!r}")
        tick, t_ms, ranges, tdoa = _parse_ranges(fn, bytes(args[1]), set(rec["nodes"]), _registry(stub))
        if (tick, t_ms) != (rec["tick"], rec["t_ms"]):
            raise ContractError(f"{fn}: ranges are of tick {tick} (t_ms {t_ms}) but the positions of tick "
                                f"{rec['tick']} (t_ms {rec['t_ms']})")
        if stub.get_state(ev_key(tick)) is not None:  # else an early Assess could leave these ranges unchecked
            raise ContractError(f"{fn}: tick {tick} has already been assessed; its evidence is closed")
        if ranges or tdoa:
            key = rng_key(tick, msp)
            if stub.get_state(key) is not None:
                raise ContractError(f"{fn}: {msp} has already recorded ranges for tick {tick}")
            stub.put_state(key, canonical_json({"msp": msp, "ranges": ranges, "t_ms": t_ms, "tick": tick,
                                                **({"tdoa": tdoa} if tdoa else {})}))
        return canonical_json({"nodes": rec["nodes"], "ranges": len(ranges), "t_ms": t_ms, "tick": tick,
                               **({"tdoa": len(tdoa)} if tdoa else {})})

    def _fn_GetRanges(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 1)
        tick = parse_int_arg(fn, "tick", args[0], 0, MAX_INT)
        prefix = f"rng/{tick:015d}/"
        recs = [json.loads(v) for _, v in stub.get_state_by_range(prefix, prefix[:-1] + "0")]
        return canonical_json({"records": recs, "tick": tick})

    # -- the check ------------------------------------------------------------
    def _fn_Assess(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        """``Assess(tick)``: run the check on the tick's evidence (once; later calls only read)
        and return ``{"suspects": [ids]}``."""
        check_args(fn, args, 1)
        require_role(stub, fn, (ROLE_ADMIN, ROLE_CLIENT))
        tick = parse_int_arg(fn, "tick", args[0], 0, MAX_INT)
        # (a transaction does not read its own writes: the suspects are what _assess computed)
        suspects = self._assess(stub, tick) if stub.get_state(ev_key(tick)) is None else self._suspects(stub)
        return canonical_json({"suspects": sorted(int(k) for k in suspects)})

    def _assess(self, stub: ChaincodeStub, tick: int) -> dict[str, int]:
        """Check the tick's evidence, write what changed; the suspects after it."""
        # point reads only (one per organisation, one per tick of the window): a range scan costs
        # more on every backend and the keys are known
        owners = _registry(stub)
        ranges, tdoa = [], []
        for msp in sorted(set(owners.values())):
            raw = stub.get_state(rng_key(tick, msp))
            if raw is not None:
                doc = json.loads(raw)
                ranges += doc["ranges"]
                tdoa += doc.get("tdoa", [])
        if not ranges:
            return self._suspects(stub)  # no evidence this tick: nothing to test, nothing written
        cfg = _config(stub)
        positions = _positions_at(stub, tick)
        rows = tick_residuals(ranges, positions, cfg["bias_mm"], cfg.get("offsets_mm"))
        spare = tdoa_tests(sorted(tdoa), positions, lie_vectors(rows, positions, owners), owners) if tdoa else []
        stub.put_state(ev_key(tick), canonical_json({"pairs": rows, "tick": tick, **({"tdoa": spare} if spare else {})}))
        window, tdoa_window = [], []
        for t in range(max(0, tick - cfg["window"] + 1), tick):
            raw = stub.get_state(ev_key(t))
            if raw is not None:
                doc = json.loads(raw)
                window.append(doc["pairs"])
                tdoa_window.append(doc.get("tdoa", []))
        window.append(rows)
        tdoa_window.append(spare)
        return self._update(stub, tick, judge(window, owners, cfg, tdoa_window), cfg, owners)

    def _update(self, stub: ChaincodeStub, tick: int, verdicts: Mapping[int, Mapping[str, Any]],
                cfg: Mapping[str, Any], owners: Mapping[int, str]) -> dict[str, int]:
        """Advance each tested node's counters; write flags, suspects, log and status if they change.

        An organisation owning a suspect robot is no witness while it is suspect: its
        contradictions and tests of other nodes are discounted (listed in the flag as
        ``discounted``), so a caught liar, or colluder, stops helping to flag honest nodes.
        A suspect frame node (``frame_nodes``, always active) does not bar its organisation:
        two colluders active with the frame can make a frame node suspect (two against one)
        and would otherwise silence the frame's organisation, the one that tests every robot.
        A flag in which two organisations each contradict by more than ``strong_factor`` times
        the tolerance makes the node suspect at once (a lie of that size is no noise; honest
        window means stay ~4x below the tolerance)."""
        raw = stub.get_state(STATUS_KEY)
        status = {} if raw is None else {int(k): list(v) for k, v in json.loads(raw)["nodes"].items()}
        suspects = self._suspects(stub)
        frame = set(cfg.get("frame_nodes", ()))
        barred = {owners[int(n)] for n in suspects if int(n) in owners and int(n) not in frame}
        new_suspects = dict(suspects)
        events = []
        contras = {n: [o for o in verdicts[n]["contra"] if o not in barred] for n in sorted(verdicts)}
        kept, outweighs = _explain_away(verdicts, contras, owners)
        for node in sorted(verdicts):
            v = verdicts[node]
            contra = contras[node]
            tested = [o for o in v["tested"] if o not in barred]
            flags, clean, since = status.get(node, [0, 0, -1])
            if node not in kept and len(contra) >= 2:
                pass  # outweighed by a neighbour it contradicts: neither flagged nor clean
            elif len(contra) >= 2:
                flags, clean = flags + 1, 0
                strong = _strong_orgs(v["pairs"], contra, cfg)
                stub.put_state(flag_key(node, tick), canonical_json(
                    {"contra": contra, "node": node, "pairs": v["pairs"], "tested": tested, "tick": tick,
                     "window": cfg["window"], **({"strong": strong} if len(strong) >= 2 else {}),
                     **({"discounted": sorted(set(v["contra"]) - set(contra))} if len(contra) < len(v["contra"])
                        else {}), **({"outweighs": outweighs[node]} if outweighs.get(node) else {})}))
                if since < 0 and (flags >= cfg["flags_to_suspect"] or len(strong) >= 2):
                    since = tick
                    new_suspects[str(node)] = tick
                    events.append({"event": "suspect", "node": node, "tick": tick, "by": contra})
            elif len(tested) >= 2 and not contra:
                flags = 0
                if since >= 0:
                    clean += 1
                    if clean >= cfg["clean_to_clear"]:
                        events.append({"event": "cleared", "node": node, "tick": tick, "by": "data",
                                       "suspect_since": since})
                        since, clean = -1, 0
                        new_suspects.pop(str(node), None)
            if [flags, clean, since] == [0, 0, -1]:
                status.pop(node, None)
            else:
                status[node] = [flags, clean, since]
        new_raw = canonical_json({"nodes": {str(k): status[k] for k in sorted(status)}})
        if (raw is not None or status) and (raw is None or bytes(raw) != new_raw):  # only changes are written
            stub.put_state(STATUS_KEY, new_raw)
        if new_suspects != suspects:
            stub.put_state(SUSPECTS_KEY, canonical_json({"suspects": new_suspects}))
        if events:  # one log write per transaction: the key's history is one entry per change
            stub.put_state(LOG_KEY, canonical_json({"events": events, "tick": tick}))
        return new_suspects

    def _suspects(self, stub: ChaincodeStub) -> dict[str, int]:
        raw = stub.get_state(SUSPECTS_KEY)
        return {} if raw is None else dict(json.loads(raw)["suspects"])

    # -- reads ------------------------------------------------------------------
    def _fn_GetSuspects(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        """``{"suspects": {id: since tick}, "status": {id: [flags, clean, since]}}``."""
        check_args(fn, args, 0)
        raw = stub.get_state(STATUS_KEY)
        status = {} if raw is None else json.loads(raw)["nodes"]
        return canonical_json({"status": status, "suspects": self._suspects(stub)})

    def _fn_GetSuspectHistory(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 0)
        out = [{"tx_id": h.tx_id, "value": json.loads(h.value)} for h in stub.get_history_for_key(SUSPECTS_KEY)
               if not h.is_delete]
        log = [{"tx_id": h.tx_id, "value": json.loads(h.value)} for h in stub.get_history_for_key(LOG_KEY)
               if not h.is_delete]
        return canonical_json({"log": log, "suspects": out})

    def _fn_GetFlags(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        """``GetFlags(node, t0, t1)``: the flag evidence of ``node`` in ticks ``t0..t1``."""
        check_args(fn, args, 3)
        node = parse_int_arg(fn, "node", args[0], 1, MAX_NODE_ID)
        t0 = parse_int_arg(fn, "t0", args[1], 0, MAX_INT)
        t1 = parse_int_arg(fn, "t1", args[2], 0, MAX_INT)
        if t1 < t0 or t1 - t0 >= MAX_FLAG_RANGE:
            raise ContractError(f"{fn}: tick range {t0}..{t1} must be ascending and under {MAX_FLAG_RANGE} ticks")
        flags = [json.loads(v) for _, v in stub.get_state_by_range(flag_key(node, t0), flag_key(node, t1 + 1))]
        return canonical_json({"flags": flags, "node": node})

    # -- clearing by the organisations --------------------------------------------
    def _fn_ApproveClear(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        """``ApproveClear(node)`` by an admin; clears the suspicion once a majority of the
        node-owning organisations approved it (for the current suspicion only)."""
        check_args(fn, args, 1)
        msp = require_role(stub, fn, (ROLE_ADMIN,))
        node = parse_int_arg(fn, "node", args[0], 1, MAX_NODE_ID)
        owners = _registry(stub)
        orgs = sorted(set(owners.values()))
        if msp not in orgs:
            raise ContractError(f"{fn}: {msp} owns no node and cannot vote")
        suspects = self._suspects(stub)
        since = suspects.get(str(node))
        if since is None:
            raise ContractError(f"{fn}: node {node} is not suspect")
        raw = stub.get_state(approve_key(node))
        prev = None if raw is None else json.loads(raw)
        votes = set(prev["msps"]) if prev is not None and prev["since"] == since else set()
        votes.add(msp)
        need = len(orgs) // 2 + 1
        if len(votes) >= need:
            del suspects[str(node)]
            stub.put_state(SUSPECTS_KEY, canonical_json({"suspects": suspects}))
            stub.put_state(approve_key(node), canonical_json({"msps": [], "since": -1}))
            raw_st = stub.get_state(STATUS_KEY)
            status = {} if raw_st is None else json.loads(raw_st)["nodes"]
            status.pop(str(node), None)
            stub.put_state(STATUS_KEY, canonical_json({"nodes": status}))
            stub.put_state(LOG_KEY, canonical_json({"events": [{"by": sorted(votes), "event": "cleared",
                                                                 "node": node, "suspect_since": since}],
                                                     "tick": None}))
            return canonical_json({"cleared": True, "node": node, "votes": sorted(votes), "need": need})
        stub.put_state(approve_key(node), canonical_json({"msps": sorted(votes), "since": since}))
        return canonical_json({"cleared": False, "node": node, "votes": sorted(votes), "need": need})
