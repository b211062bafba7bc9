"""Export a run folder (``run`` or ``replay``) as MCAP with standard ROS 2 messages, or as a ROS 2 bag.

Built from the run's own files (``positions.csv``, ``roles.csv``,
``summary.json``), so any finished run can be exported and the pipeline needs
no hook. Channels (ROS 2 names, ``cdr`` encoding, ``ros2msg`` schemas, so
Foxglove and ``mcap-ros2-support`` decode them):

* ``/uwbledger/n_<id>/pose`` -- ``geometry_msgs/msg/PoseStamped``, UWB estimate;
* ``/uwbledger/n_<id>/reference`` -- same type, ground truth / motion capture;
* ``/uwbledger/roles`` and ``/uwbledger/roles_reference`` --
  ``uwbledger_msgs/msg/Roles`` (definition: :data:`uwbledger.ros2.msgs.ROLES_MSG`),
  the allocation computed at each tick from UWB and from the reference;
* ``/uwbledger/markers`` -- ``visualization_msgs/msg/MarkerArray``: per node a
  sphere at the estimate coloured by the role it measured with (red active, blue passive)
  and a label, for Foxglove's 3-D panel;
* ``/uwb/tof/n_<i>/n_<j>/distance`` -- ``sensor_msgs/msg/Range``, only when the
  ranges are given (``replay`` passes its recording; a simulated ``run`` does
  not keep its raw ranges in the run folder).

``header.frame_id`` is ``"mocap"`` for a replay (positions after the rigid
alignment) and ``"uwb"`` for a simulated run (relative UWB frame: node 1 at the
origin, node 2 on +x). Stamps: seconds since the run's start plus the run's
start epoch: for a replay the recording's own clock origin (so exported ranges
and poses line up with the recording), for a simulated run the scenario's
``start_time`` (``summary.json`` ``start_time_unix_s``; runs written before it
existed get :data:`uwbledger.scenario.DEFAULT_START_TIME`).

``Roles.cost`` is the allocation's cost on the positions it was computed from:
for the UWB allocation the value the ``roleallocation`` contract stored with
it when the run has an embedded ledger (and ``ledger_tx`` its transaction id),
else recomputed from the estimates in ``positions.csv``; for the reference the
authors' ``tiers-triangles`` cost on the reference positions (never recorded on
a ledger: ``ledger_tx`` is empty).
CDR serialization is rosbags' (the same bytes the DDS bridge sends).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Iterator

from uwbledger.errors import UwbledgerError
from uwbledger.report.summary import start_epoch_s
from uwbledger.ros2 import msgs

ROLES_REFERENCE_TOPIC = "/uwbledger/roles_reference"
ROLES_TOPIC = "/uwbledger/roles"
MARKERS_TOPIC = "/uwbledger/markers"


class ExportError(UwbledgerError, ValueError):
    """The run folder cannot be exported (message names the file and problem)."""


def _read_run(run_dir: Path) -> tuple[dict[str, Any], list[dict[str, str]], list[dict[str, str]]]:
    for name in ("summary.json", "positions.csv", "roles.csv"):
        if not (run_dir / name).is_file():
            raise ExportError(f"{run_dir / name}: missing; is {run_dir} a finished run folder?")
    summary = json.loads((run_dir / "summary.json").read_text())
    with open(run_dir / "positions.csv", newline="") as fh:
        pos = list(csv.DictReader(fh))
    with open(run_dir / "roles.csv", newline="") as fh:
        roles = list(csv.DictReader(fh))
    return summary, pos, roles


def run_messages(run_dir: str | Path, ranges_from: Any = None) -> Iterator[tuple[str, str, int, Any]]:
    """Yield ``(topic, msgtype, log_time_ns, message)`` for a run folder, in time order per kind."""
    run_dir = Path(run_dir)
    summary, pos, roles = _read_run(run_dir)
    rp = summary.get("replay")
    frame = "mocap" if rp else "uwb"
    t0 = start_epoch_s(summary)  # Unix time of run time 0
    on_ledger = ledger_assignments(run_dir / "ledger")
    uwb_cost = _uwb_cost_name(summary)
    out: list[tuple[str, str, int, Any]] = []
    for row in pos:
        t = t0 + float(row["t"])
        nid = int(row["node"])
        est = (float(row["x_est"]), float(row["y_est"]), float(row["z_est"]))
        ref = tuple(float(row[c]) for c in ("x_true", "y_true", "z_true"))
        ns = int(round(t * 1e9))
        out.append((f"/uwbledger/n_{nid}/pose", msgs.POSE_STAMPED, ns, msgs.pose_stamped(t, frame, est)))
        if all(v == v for v in ref):  # no reference for a node -> no message (never NaN)
            out.append((f"/uwbledger/n_{nid}/reference", msgs.POSE_STAMPED, ns, msgs.pose_stamped(t, frame, ref)))
    xy_est: dict[int, dict[int, tuple[float, float]]] = {}
    xy_true: dict[int, dict[int, tuple[float, float]]] = {}
    for row in pos:
        xy_est.setdefault(int(row["tick"]), {})[int(row["node"])] = (float(row["x_est"]), float(row["y_est"]))
        xy_true.setdefault(int(row["tick"]), {})[int(row["node"])] = (float(row["x_true"]), float(row["y_true"]))
    est_by_tick: dict[int, dict[int, tuple[float, float, float]]] = {}
    role_by_tick: dict[int, dict[int, bool]] = {}  # role while measuring (positions.csv), as the live view
    for row in pos:
        est_by_tick.setdefault(int(row["tick"]), {})[int(row["node"])] = (
            float(row["x_est"]), float(row["y_est"]), float(row["z_est"]))
        role_by_tick.setdefault(int(row["tick"]), {})[int(row["node"])] = row["role"] == "active"
    by_tick: dict[int, list[dict[str, str]]] = {}
    for row in roles:
        by_tick.setdefault(int(row["tick"]), []).append(row)
    for tick, rows in sorted(by_tick.items()):
        t = t0 + float(rows[0]["t"])
        ns = int(round(t * 1e9))
        ids = [int(r["node"]) for r in rows]
        for topic, col, src in ((ROLES_TOPIC, "role_uwb", "uwb"), (ROLES_REFERENCE_TOPIC, "role_reference", "mocap")):
            act = [r[col] == "active" for r in rows]
            if src == "uwb" and tick in on_ledger:
                cost, tx_id = on_ledger[tick]
            else:
                xy = xy_true[tick] if src == "mocap" else xy_est[tick]
                cost = _cost(xy, ids, act, "tiers-triangles" if src == "mocap" else uwb_cost)
                tx_id = ""
            out.append((topic, msgs.ROLES_TYPE, ns, msgs.roles_msg(t, frame, tick, ids, act, cost, src, tx_id)))
        if tick in est_by_tick:  # 3-D view: estimates coloured by the role each node measured with
            out.append((MARKERS_TOPIC, msgs.MARKER_ARRAY, ns, msgs.role_markers(
                t, frame, est_by_tick[tick], role_by_tick[tick], lifetime_s=0.0)))
    if ranges_from is not None:
        for (i, j), (ts, rs) in ranges_from.ranges.items():
            topic = f"/uwb/tof/n_{i}/n_{j}/distance"
            for tt, r in zip(ts, rs):
                t = t0 + float(tt)
                out.append((topic, msgs.RANGE, int(round(t * 1e9)), msgs.range_msg(t, f"n_{i}", float(r))))
    out.sort(key=lambda m: m[2])
    yield from out


def ledger_assignments(ledger_dir: Path) -> dict[int, tuple[float, str]]:
    """tick -> (cost, transaction id) of every role assignment on an embedded ledger (read-only); {} if none."""
    from uwbledger.ledger.api import ROLE_ALLOCATION
    from uwbledger.ledger.embedded.store import DB_NAME, Store

    if not (ledger_dir / DB_NAME).is_file():
        return {}
    store = Store(ledger_dir / DB_NAME, readonly=True)
    try:
        rows = store.range(ROLE_ALLOCATION, "assign/0", "assign/:")  # zero-padded ticks; not assign/latest
        out = {}
        for _, value, _ in rows:
            a = json.loads(value)
            out[int(a["tick"])] = (float(a["cost"]), str(a["tx_id"]))
        return out
    finally:
        store.close()


def _uwb_cost_name(summary: dict[str, Any]) -> str:
    """The primary chain's allocation cost function, as the run recorded it."""
    cfg = (summary.get("ledger_check") or {}).get("config_on_ledger") or {}
    rp_roles = (summary.get("replay") or {}).get("roles") or {}
    return str(summary.get("role_cost") or cfg.get("cost") or rp_roles.get("cost") or "tiers-triangles")


def _cost(xy: dict[int, tuple[float, float]], ids: list[int], active: list[bool], cost: str) -> float:
    """The allocation's cost (:func:`uwbledger.roles.costs.set_cost`) on the given planar positions."""
    import numpy as np

    from uwbledger.roles.costs import set_cost

    p2 = np.array([xy[i] for i in ids], dtype=float)
    if not np.isfinite(p2).all():
        return 0.0  # a node without a position: no cost can be computed (never NaN in a message)
    return float(set_cost(p2, tuple(int(j) for j, a in enumerate(active) if a), cost))


def export_mcap(run_dir: str | Path, *, ranges_from: Any = None, path: str | Path | None = None) -> Path:
    """Write ``run_dir/run.mcap`` (or ``path``) and return its path. Refuses to overwrite."""
    from mcap.writer import CompressionType, Writer

    run_dir = Path(run_dir)
    dest = Path(path) if path is not None else run_dir / "run.mcap"
    if dest.exists():
        raise ExportError(f"{dest} already exists (nothing was changed)")
    items = list(run_messages(run_dir, ranges_from))
    tmp = dest.with_suffix(".mcap.partial")
    with open(tmp, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD if _has_zstd() else CompressionType.LZ4)
        w.start(profile="ros2", library="uwbledger")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        seq: dict[str, int] = {}
        for topic, msgtype, ns, msg in items:
            if msgtype not in schemas:
                schemas[msgtype] = w.register_schema(name=msgtype, encoding="ros2msg",
                                                     data=msgs.msgdef_text(msgtype).encode())
            if topic not in channels:
                channels[topic] = w.register_channel(topic=topic, message_encoding="cdr", schema_id=schemas[msgtype])
            seq[topic] = seq.get(topic, 0) + 1
            w.add_message(channels[topic], log_time=ns, data=msgs.serialize(msg, msgtype), publish_time=ns,
                          sequence=seq[topic])
        w.finish()
    tmp.replace(dest)
    return dest


def _has_zstd() -> bool:
    try:
        import zstandard  # noqa: F401
    except ImportError:
        return False
    return True


def export_rosbag2(run_dir: str | Path, *, ranges_from: Any = None, path: str | Path | None = None) -> Path:
    """Write a ROS 2 bag folder (sqlite3 storage, metadata version 8) ``run_dir/rosbag2`` and return it."""
    from rosbags.rosbag2 import Writer

    run_dir = Path(run_dir)
    dest = Path(path) if path is not None else run_dir / "rosbag2"
    if dest.exists():
        raise ExportError(f"{dest} already exists (nothing was changed)")
    ts = msgs.typestore()
    items = list(run_messages(run_dir, ranges_from))
    with Writer(dest, version=8) as w:
        conns: dict[str, Any] = {}
        for topic, msgtype, ns, msg in items:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], ns, msgs.serialize(msg, msgtype))
    return dest
