"""Reading ROS 2 recordings (sqlite3 or MCAP bags, via rosbags) of UWB ranges and motion capture.

Conventions of the TIERS lab (configurable with :class:`TopicPatterns`):

* ranges: ``sensor_msgs/msg/Range`` on ``/uwb/tof/n_<i>/n_<j>/distance``
  (``range`` in metres; a pair may be spelled in either order, e.g. ``n_7/n_5``);
* motion capture: ``geometry_msgs/msg/PoseStamped`` on
  ``/vrpn_client_node/<body>/pose`` (metres, in the mocap's own frame).

Times: by default the message header stamps (the sensors' clock, seconds),
which in the TIERS recordings are consistent between ranges and mocap; the
bag's receive time can be chosen instead (``time_source="receive"``).

The pure helpers (:func:`ranges_at`, :func:`mocap_at`, :func:`mean_ranges`,
:func:`mapping_residuals`, :func:`rigid_align`) take arrays and do no I/O.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
from numpy.typing import NDArray

from uwbledger.errors import UwbledgerError

FloatArray = NDArray[np.float64]


class BagError(UwbledgerError, ValueError):
    """A recording cannot be used: the message names the file/topic and the problem."""


@dataclass(frozen=True)
class TopicPatterns:
    """Regular expressions selecting the range and mocap topics.

    ``ranges`` must have named groups ``i`` and ``j`` (node ids); ``mocap`` a
    named group ``body``.
    """

    ranges: str = r"^/uwb/tof/n_(?P<i>\d+)/n_(?P<j>\d+)/distance$"
    mocap: str = r"^/vrpn_client_node/(?P<body>[^/]+)/pose$"

    def __post_init__(self) -> None:
        for name, pat, groups in (("ranges", self.ranges, {"i", "j"}), ("mocap", self.mocap, {"body"})):
            try:
                rx = re.compile(pat)
            except re.error as exc:
                raise BagError(f"topic pattern {name} {pat!r} is not a valid regular expression: {exc}") from exc
            if not groups <= set(rx.groupindex):
                raise BagError(f"topic pattern {name} {pat!r} needs the named groups {sorted(groups)}")


@dataclass
class Recording:
    """Ranges and mocap of one recording. Times are seconds on the chosen clock."""

    source: str
    #: (i, j) with i < j -> (t (m,), range_m (m,)), sorted by time, duplicates removed
    ranges: dict[tuple[int, int], tuple[FloatArray, FloatArray]]
    #: body -> (t (m,), xyz (m, 3) metres, mocap frame), sorted by time
    mocap: dict[str, tuple[FloatArray, FloatArray]]
    duplicates_dropped: int = 0
    rejected: dict[str, int] = field(default_factory=dict)  #: reason -> count of samples refused

    @property
    def node_ids(self) -> tuple[int, ...]:
        return tuple(sorted({n for p in self.ranges for n in p}))

    @property
    def t_start(self) -> float:
        ts = [t[0] for t, _ in self.ranges.values()] + [t[0] for t, _ in self.mocap.values()]
        return float(min(ts))

    @property
    def t_end(self) -> float:
        ts = [t[-1] for t, _ in self.ranges.values()] + [t[-1] for t, _ in self.mocap.values()]
        return float(max(ts))

    def rate_hz(self, pair: tuple[int, int]) -> float:
        t, _ = self.ranges[pair]
        return float((len(t) - 1) / (t[-1] - t[0])) if len(t) > 1 else 0.0


def _stamp(msg) -> float:
    return float(msg.header.stamp.sec) + float(msg.header.stamp.nanosec) * 1e-9


def read_bag(path: str | Path, topics: TopicPatterns | None = None, *, time_source: str = "header") -> Recording:
    """Read ranges and mocap from a ROS 2 bag folder (sqlite3 or MCAP storage) or ``.mcap`` file.

    Non-finite or negative ranges and non-finite poses are refused (counted in
    ``Recording.rejected``); exact duplicates (same pair, stamp and value — the
    TIERS recording has topics published twice) are dropped.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    topics = topics or TopicPatterns()
    if time_source not in ("header", "receive"):
        raise BagError(f"time_source must be 'header' or 'receive', got {time_source!r}")
    p = Path(path)
    if not p.exists():
        raise BagError(f"{p}: no such bag folder or file")
    rx_r, rx_m = re.compile(topics.ranges), re.compile(topics.mocap)
    raw_r: dict[tuple[int, int], list[tuple[float, float]]] = {}
    raw_m: dict[str, list[tuple[float, float, float, float]]] = {}
    rejected: dict[str, int] = {}
    try:
        reader_cm = AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        with reader_cm as reader:
            conns = []
            for c in reader.connections:
                if rx_r.match(c.topic):
                    if c.msgtype != "sensor_msgs/msg/Range":
                        raise BagError(f"{p}: topic {c.topic} has type {c.msgtype}, expected sensor_msgs/msg/Range")
                    conns.append(c)
                elif rx_m.match(c.topic):
                    if c.msgtype != "geometry_msgs/msg/PoseStamped":
                        raise BagError(f"{p}: topic {c.topic} has type {c.msgtype}, expected geometry_msgs/msg/PoseStamped")
                    conns.append(c)
            if not conns:  # rosbags reads *every* connection when given an empty list
                raise BagError(f"{p}: no range topics match {topics.ranges!r} "
                               f"(topics: {sorted(c.topic for c in reader.connections)[:10]})")
            for c, t_ns, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, c.msgtype)
                t = _stamp(msg) if time_source == "header" else t_ns * 1e-9
                mr = rx_r.match(c.topic)
                if mr:
                    i, j = int(mr.group("i")), int(mr.group("j"))
                    r = float(msg.range)
                    if i == j:
                        rejected["self-range topic"] = rejected.get("self-range topic", 0) + 1
                    elif not np.isfinite(r) or r < 0:
                        rejected["non-finite or negative range"] = rejected.get("non-finite or negative range", 0) + 1
                    else:
                        raw_r.setdefault((min(i, j), max(i, j)), []).append((t, r))
                else:
                    body = rx_m.match(c.topic).group("body")  # type: ignore[union-attr]
                    q = msg.pose.position
                    xyz = (float(q.x), float(q.y), float(q.z))
                    if not all(np.isfinite(xyz)):
                        rejected["non-finite pose"] = rejected.get("non-finite pose", 0) + 1
                    else:
                        raw_m.setdefault(body, []).append((t, *xyz))
    except BagError:
        raise
    except Exception as exc:  # rosbags raises several types for unreadable bags
        raise BagError(f"{p}: cannot read as a ROS 2 bag: {type(exc).__name__}: {exc}") from exc
    if not raw_r:
        raise BagError(f"{p}: no range topics match {topics.ranges!r}")
    ranges = {}
    dups = 0
    for pair, rows in raw_r.items():
        a = np.array(sorted(set(rows)), dtype=np.float64)  # set(): drop exact duplicates
        dups += len(rows) - len(a)
        ranges[pair] = (a[:, 0].copy(), a[:, 1].copy())
    mocap = {}
    for body, rows in raw_m.items():
        a = np.array(sorted(rows), dtype=np.float64)
        mocap[body] = (a[:, 0].copy(), a[:, 1:4].copy())
    return Recording(str(p), dict(sorted(ranges.items())), dict(sorted(mocap.items())), dups, rejected)


# --- pure helpers -------------------------------------------------------------


def ranges_at(rec_ranges: Mapping[tuple[int, int], tuple[FloatArray, FloatArray]], node_ids: Iterable[int],
              times: FloatArray, max_age_s: float = 0.3) -> FloatArray:
    """Time-align asynchronous ranges onto tick times: (T, n, n) symmetric matrix, metres, NaN = none.

    For each pair and tick ``t`` the newest range with stamp in ``(t - max_age_s, t]`` (causal
    zero-order hold, as a live 5 Hz loop would see it). At about 7 Hz per pair
    and ``max_age_s = 0.3`` nearly every tick has every pair.
    """
    ids = list(node_ids)
    idx = {nid: k for k, nid in enumerate(ids)}
    times = np.asarray(times, dtype=np.float64)
    out = np.full((len(times), len(ids), len(ids)), np.nan)
    for (i, j), (t, r) in rec_ranges.items():
        if i not in idx or j not in idx:
            continue
        pos = np.searchsorted(t, times, side="right") - 1  # newest sample <= tick time
        ok = pos >= 0
        pos_c = np.clip(pos, 0, len(t) - 1)
        ok &= times - t[pos_c] < max_age_s
        vals = np.where(ok, r[pos_c], np.nan)
        out[:, idx[i], idx[j]] = vals
        out[:, idx[j], idx[i]] = vals
    return out


def mocap_at(t: FloatArray, xyz: FloatArray, times: FloatArray, max_gap_s: float = 0.1) -> FloatArray:
    """Mocap positions (metres, mocap frame) linearly interpolated at ``times``; NaN where no sample is near."""
    times = np.asarray(times, dtype=np.float64)
    out = np.stack([np.interp(times, t, xyz[:, c]) for c in range(3)], axis=1)
    pos = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
    gap = np.minimum(np.abs(times - t[pos - 1]), np.abs(t[pos] - times))
    bad = (times < t[0] - max_gap_s) | (times > t[-1] + max_gap_s) | (gap > max_gap_s)
    out[bad] = np.nan
    return out


def mean_ranges(rec_ranges: Mapping[tuple[int, int], tuple[FloatArray, FloatArray]],
                node_ids: Iterable[int]) -> FloatArray:
    """Median of every pair's ranges over the whole recording, (n, n) metres, NaN = pair never ranged.

    The median (robust to NLOS outliers) of a static pair is what "averaged over
    the recording" means for locating fixed nodes.
    """
    ids = list(node_ids)
    idx = {nid: k for k, nid in enumerate(ids)}
    out = np.full((len(ids), len(ids)), np.nan)
    for (i, j), (_, r) in rec_ranges.items():
        if i in idx and j in idx:
            out[idx[i], idx[j]] = out[idx[j], idx[i]] = float(np.median(r))
    return out


def mapping_residuals(rec: Recording, node_body: Mapping[int, str]) -> dict[tuple[int, int], tuple[float, float]]:
    """For each pair of mocap-carrying nodes: (median, std) of UWB range minus mocap distance, metres."""
    out = {}
    for a, b in itertools.combinations(sorted(node_body), 2):
        pair = (a, b)
        if pair not in rec.ranges:
            continue
        t, r = rec.ranges[pair]
        pa = mocap_at(*rec.mocap[node_body[a]], t)
        pb = mocap_at(*rec.mocap[node_body[b]], t)
        d = np.linalg.norm(pa - pb, axis=1)
        e = (r - d)[np.isfinite(d)]
        out[pair] = (float(np.median(e)), float(np.std(e)))
    return out


def mapping_score(rec: Recording, node_body: Mapping[int, str]) -> float:
    """Disagreement of a node -> body assignment with the data: sum over pairs of std + |median offset - common|.

    Lower is better; the right assignment makes UWB ranges track mocap distances
    (small spread) with one common bias.
    """
    res = mapping_residuals(rec, node_body)
    if not res:
        raise BagError("no pair of mapped nodes has ranges: cannot score the mapping")
    med = np.array([m for m, _ in res.values()])
    sd = np.array([s for _, s in res.values()])
    return float(sd.sum() + np.abs(med - np.median(med)).sum())


def best_mapping(rec: Recording, nodes: Iterable[int], bodies: Iterable[str]) -> list[tuple[float, dict[int, str]]]:
    """All assignments of ``bodies`` to ``nodes``, scored by :func:`mapping_score`, best first."""
    nodes, bodies = list(nodes), list(bodies)
    if len(nodes) != len(bodies):
        raise BagError(f"{len(nodes)} nodes but {len(bodies)} bodies")
    scored = [(mapping_score(rec, dict(zip(nodes, perm))), dict(zip(nodes, perm)))
              for perm in itertools.permutations(bodies)]
    return sorted(scored, key=lambda s: s[0])


@dataclass(frozen=True)
class RigidAlignment:
    """``y = R @ x + t`` maps the UWB frame into the mocap frame (metres)."""

    R: FloatArray  #: (3, 3) proper rotation (det = +1)
    t: FloatArray  #: (3,) metres
    dim: int  #: 2: rotation about z + translation (z offset: mean); 3: full 3-D
    rms_m: float  #: residual RMS over the points used, metres
    rms_reflected_m: float  #: residual RMS had a reflection been allowed (a check on the frame's handedness)
    n_points: int

    def apply(self, x: FloatArray) -> FloatArray:
        return np.asarray(x, float) @ self.R.T + self.t

    def describe(self) -> str:
        yaw = float(np.degrees(np.arctan2(self.R[1, 0], self.R[0, 0])))
        return (f"{self.dim}-D rigid alignment (Kabsch, proper rotation) of the UWB frame onto mocap: "
                f"yaw {yaw:.2f} deg, translation ({self.t[0]:.3f}, {self.t[1]:.3f}, {self.t[2]:.3f}) m, "
                f"residual RMS {self.rms_m:.3f} m over {self.n_points} points "
                f"(with reflection allowed: {self.rms_reflected_m:.3f} m)")


def rigid_align(src: FloatArray, dst: FloatArray, dim: int = 2) -> RigidAlignment:
    """Best rigid transform (no scale) taking ``src`` (m, 3) onto ``dst`` (m, 3), Kabsch/Umeyama via SVD.

    Rows with any NaN are ignored. ``dim=2`` fits a rotation about z and an xy
    translation (z offset = mean difference): right for planar robots where the
    UWB z is not observed. A reflection is never applied; the RMS with
    reflection allowed is reported so a mirrored UWB frame is caught.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    ok = np.all(np.isfinite(src), axis=1) & np.all(np.isfinite(dst), axis=1)
    a, b = src[ok], dst[ok]
    if len(a) < dim:
        raise ValueError(f"need at least {dim} finite point pairs for a {dim}-D alignment, got {len(a)}")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    A, B = a[:, :dim] - ca[:dim], b[:, :dim] - cb[:dim]
    U, _, Vt = np.linalg.svd(A.T @ B)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    D = np.eye(dim)
    D[-1, -1] = d
    Rp = Vt.T @ D @ U.T  # proper
    Rr = Vt.T @ U.T  # unconstrained (may reflect)
    R = np.eye(3)
    R[:dim, :dim] = Rp
    t = cb - R @ ca
    if dim == 2:
        t[2] = cb[2] - ca[2]

    def rms(Rm: FloatArray) -> float:
        R3 = np.eye(3)
        R3[:dim, :dim] = Rm
        tt = cb - R3 @ ca
        res = (a @ R3.T + tt - b)[:, :dim]
        return float(np.sqrt(np.mean(np.sum(res ** 2, axis=1))))

    return RigidAlignment(R, t, dim, rms(Rp), rms(Rr), int(len(a)))


def estimate_lag(rec: Recording, node_body: Mapping[int, str], max_lag_s: float = 0.5,
                 step_s: float = 0.01) -> tuple[float, float, float]:
    """Time lag of the ranges behind the mocap (seconds): range stamped ``t`` matches mocap at ``t - lag``.

    Grid search over ``[-max_lag_s, max_lag_s]``: the lag minimising the pooled
    spread of (UWB range - mocap distance) about each pair's median, over the
    pairs of mocap nodes whose distance changes (> 5 cm). Returns
    ``(lag_s, spread_at_lag_m, spread_at_zero_m)``. Raises :class:`BagError`
    when no pair moves (the lag is then unobservable).
    """
    pairs = []
    for a, b in itertools.combinations(sorted(node_body), 2):
        if (a, b) not in rec.ranges:
            continue
        t, r = rec.ranges[(a, b)]
        d = np.linalg.norm(mocap_at(*rec.mocap[node_body[a]], t) - mocap_at(*rec.mocap[node_body[b]], t), axis=1)
        if np.nanmax(d) - np.nanmin(d) > 0.05:
            pairs.append((a, b, t, r))
    if not pairs:
        raise BagError("no pair of mocap nodes changes its distance: the mocap/UWB time lag cannot be estimated")

    def spread(lag: float) -> float:
        res = []
        for a, b, t, r in pairs:
            d = np.linalg.norm(mocap_at(*rec.mocap[node_body[a]], t - lag)
                               - mocap_at(*rec.mocap[node_body[b]], t - lag), axis=1)
            e = (r - d)[np.isfinite(d)]
            res.append(e - np.median(e))
        allres = np.concatenate(res)
        return float(np.sqrt(np.mean(allres ** 2)))

    lags = np.arange(-max_lag_s, max_lag_s + step_s / 2, step_s)
    sp = np.array([spread(float(lg)) for lg in lags])
    k = int(np.argmin(sp))
    return float(round(lags[k], 6)), float(sp[k]), spread(0.0)
