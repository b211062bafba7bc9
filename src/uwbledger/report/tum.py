"""Export a run folder's trajectories as TUM files, for evo (``evo_ape tum REF EST``) and other SLAM tools.

One file per node and UWB chain, and the reference beside it, in ``RUN_DIR/tum/``:

* ``n_<id>.reference.tum`` -- ground truth (simulated run) or motion capture (replay);
* ``n_<id>.<chain>.tum`` -- that chain's estimates (``positions.csv`` for the
  primary chain, ``positions.<chain>.csv`` for the others).

A TUM line is ``stamp x y z qx qy qz qw``: stamp in seconds (Unix time: the
run's start epoch plus the tick time, as the MCAP and bag exports), position in
metres in the run's frame, orientation the identity (positions only). Ticks
without a reference position (a replayed node the motion capture lost) are left
out of both files, so that every estimate has its reference at the same stamp.
``evo_ape tum n_3.reference.tum n_3.improved.tum --project_to_plane xy``
reproduces ``summary.json``'s ``variants.improved.nodes["3"].rmse_m`` (the
planar RMSE) up to the files' resolution (0.1 mm reference, 1 mm estimates).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from uwbledger.errors import UwbledgerError
from uwbledger.report.summary import secondary_positions_name, start_epoch_s


class ExportError(UwbledgerError, ValueError):
    """The run folder cannot be exported as TUM (the message names the file and the problem)."""


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _chain_files(run_dir: Path, summary: dict) -> tuple[dict[str, Path], list[str]]:
    """chain name -> its positions file (primary first), and the secondary chains that have none.

    ``positions.csv`` must exist; a run written before the secondary chains' files
    existed has only the primary chain's estimates.
    """
    primary = str(summary.get("primary_variant", "uwb"))
    out = {primary: run_dir / "positions.csv"}
    if not out[primary].is_file():
        raise ExportError(f"{out[primary]}: missing; is {run_dir} a finished run folder?")
    missing = []
    for name in summary.get("variants", {}):
        p = run_dir / secondary_positions_name(name)
        if name == primary:
            continue
        if p.is_file():
            out[name] = p
        else:
            missing.append(name)
    return out, missing


def _line(t: float, x: float, y: float, z: float) -> str:
    return f"{t:.6f} {x:.4f} {y:.4f} {z:.4f} 0 0 0 1\n"


def export_tum(run_dir: str | Path, out: str | Path | None = None) -> tuple[list[Path], list[str]]:
    """Write the TUM files of a run folder into ``out`` (default ``run_dir/tum``; must not exist).

    Returns the written paths (references first, then per chain) and the names
    of the chains left out for lack of a positions file. Raises
    :class:`ExportError` for a folder that is not a finished run; nothing is
    written then.
    """
    run_dir = Path(run_dir)
    if not (run_dir / "summary.json").is_file():
        raise ExportError(f"{run_dir / 'summary.json'}: missing; is {run_dir} a finished run folder?")
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        raise ExportError(f"{run_dir / 'summary.json'}: not readable JSON ({exc})") from None
    dest = Path(out) if out is not None else run_dir / "tum"
    if dest.exists():
        raise ExportError(f"{dest} already exists (nothing was changed)")
    files, missing = _chain_files(run_dir, summary)
    t0 = start_epoch_s(summary)
    texts: dict[str, list[str]] = {}
    for chain, path in files.items():
        for r in _rows(path):
            try:
                t = t0 + float(r["t"])
                ref = tuple(float(r[c]) for c in ("x_true", "y_true", "z_true"))
                est = tuple(float(r[c]) for c in ("x_est", "y_est", "z_est"))
                nid = int(r["node"])
            except (KeyError, ValueError) as exc:
                raise ExportError(f"{path}: malformed row {r} ({exc})") from None
            if not all(math.isfinite(v) for v in ref + est):
                continue
            if chain == next(iter(files)):  # the reference once, from the primary chain's file
                texts.setdefault(f"n_{nid}.reference.tum", []).append(_line(t, *ref))
            texts.setdefault(f"n_{nid}.{chain}.tum", []).append(_line(t, *est))
    tmp = dest.with_name(dest.name + ".partial")
    if tmp.exists():  # left by an interrupted export of ours
        import shutil

        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    order = sorted(texts, key=lambda k: (not k.endswith(".reference.tum"), k))
    for name in order:
        (tmp / name).write_text("".join(texts[name]))
    tmp.rename(dest)
    return [dest / name for name in order], missing
