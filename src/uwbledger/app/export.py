"""``uwbledger export tum|mcap|bag RUN_DIR`` -- a finished run folder in the formats other tools read.

- ``tum``: one TUM file per node and UWB chain, the reference beside it
  (``RUN_DIR/tum/``; :func:`uwbledger.io.tum.export_tum`), for ``evo_ape``;
- ``mcap`` / ``bag``: ROS 2 messages as MCAP (``RUN_DIR/run.mcap``) or a ROS 2
  bag folder (``RUN_DIR/rosbag2``), without the raw ranges (a run folder does
  not keep them; ``run --mcap`` does).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("format", choices=("tum", "mcap", "bag"), help="what to write")
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a finished run or replay folder")
    parser.add_argument("--out", type=Path, default=None,
                        help="where to write (default: RUN_DIR/tum, RUN_DIR/run.mcap, RUN_DIR/rosbag2); must not exist")
    parser.add_argument("--json", action="store_true", help="print what was written as JSON")


def main(args: argparse.Namespace) -> int:
    try:
        if args.format == "tum":
            from uwbledger.report.tum import export_tum

            files, missing = export_tum(args.run_dir, args.out)
            written = [str(p) for p in files]
        else:
            from uwbledger.ros2.mcap_export import export_mcap, export_rosbag2

            fn = export_mcap if args.format == "mcap" else export_rosbag2
            written, missing = [str(fn(args.run_dir, path=args.out))], []
    except (ValueError, OSError) as exc:
        print(f"uwbledger export: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"format": args.format, "written": written, "chains_without_positions": missing}))
    else:
        for w in written:
            print(w)
        for m in missing:
            print(f"uwbledger export: chain {m!r} has no positions file in {args.run_dir}; not exported",
                  file=sys.stderr)
    return 0
