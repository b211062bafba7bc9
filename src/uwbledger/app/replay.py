"""``uwbledger replay BAG --mapping FILE [--out DIR] [--ledger ...] [--trust] [--mcap] [--bag-out] [--live [PORT]] [--ros2 DOMAIN] [--realtime]``.

Replays a real ROS 2 recording (sqlite3 or MCAP bag) through the 5 Hz loop of
``uwbledger run`` and writes the same ``summary.json``, ``positions.csv``,
``roles.csv`` and ``report.html`` (positions in the motion-capture frame after
the rigid alignment stated in the report). ``--mcap`` adds ``DIR/run.mcap``
(Foxglove-ready ROS 2 messages), ``--bag-out`` a ROS 2 bag folder ``DIR/rosbag2``.
"""

from __future__ import annotations

import argparse
import contextlib
import shlex
import sys
from pathlib import Path

from uwbledger.app.viewers import default_out_dir, viewer_sinks


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, metavar="BAG", help="ROS 2 bag folder (sqlite3 or MCAP) or .mcap file")
    parser.add_argument("--mapping", type=Path, required=True,
                        help="mapping TOML: node -> mocap body, fixed nodes, topics (e.g. examples/tiers-shortbag.toml)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: runs/<name>-<UTC time>)")
    parser.add_argument("--ledger", choices=("embedded", "fabric", "none"), default="embedded",
                        help="ledger backend for positions and roles, as in 'run' (default: embedded; "
                             "'none' runs in-process only)")
    parser.add_argument("--variants", default=None,
                        help="UWB chains, primary first: improved, paper, improved-crlb, team (default: improved,paper "
                             "with static frame nodes; team,improved when a frame node moves)")
    parser.add_argument("--motion-prior", type=float, default=0.1, metavar="M",
                        help="improved chains: constant-position prior per tick, metres (0 = off; default 0.1 as run)")
    parser.add_argument("--mcap", action="store_true", help="also write DIR/run.mcap (ROS 2 messages for Foxglove)")
    parser.add_argument("--bag-out", action="store_true", help="also write a ROS 2 bag folder DIR/rosbag2 (sqlite3)")
    parser.add_argument("--live", nargs="?", const=8765, type=int, default=None, metavar="PORT",
                        help="serve a Foxglove WebSocket on 127.0.0.1:PORT (default 8765) during the replay "
                             "(estimates in the UWB frame, coloured by role)")
    parser.add_argument("--ros2", type=int, default=None, metavar="DOMAIN",
                        help="publish estimates and roles to ROS 2 over DDS (loopback) during the replay")
    parser.add_argument("--trust", action="store_true",
                        help="each organisation records its nodes' ranges with its positions and the ledger's "
                             "consistency check between owners runs (docs/trust.md); needs a ledger")
    parser.add_argument("--realtime", action="store_true",
                        help="pace the ticks at the recording's speed (for --live / --ros2 viewers)")


def main(args: argparse.Namespace) -> int:
    from uwbledger.io.bags import BagError
    from uwbledger.io.mapping import MappingError, load_mapping
    from uwbledger.session.replay import replay

    try:
        mapping = load_mapping(args.mapping)
    except MappingError as exc:
        print(f"uwbledger replay: {exc}", file=sys.stderr)
        return 2
    out = args.out if args.out is not None else default_out_dir(mapping.name)
    variants = None if args.variants is None else tuple(v.strip() for v in args.variants.split(",") if v.strip())
    command = "uwbledger replay " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    from uwbledger.app.stopping import exit_code, stop_on_signals
    from uwbledger.session.loop import StopRequest, StoppedError

    stop = StopRequest()
    try:
        with stop_on_signals(stop), contextlib.ExitStack() as stack:
            sinks = viewer_sinks(stack, mapping.node_ids, live_port=args.live, ros2_domain=args.ros2,
                                 pace=1.0 if args.realtime else None)
            outcome = replay(args.bag, mapping, out, ledger=args.ledger, variants=variants, command=command,
                             sinks=sinks, motion_prior_m=args.motion_prior if args.motion_prior else None,
                             stop=stop, trust=args.trust)
    except StoppedError as exc:
        print(f"uwbledger replay: {exc}", file=sys.stderr)
        return exit_code(stop)
    except (BagError, MappingError, ValueError, FileExistsError, RuntimeError) as exc:
        print(f"uwbledger replay: {exc}", file=sys.stderr)
        return 2
    s = outcome.summary
    if stop:  # one line; the exports (if asked) are written for the ticks done
        if args.mcap or args.bag_out:
            from uwbledger.ros2.mcap_export import export_mcap, export_rosbag2

            for wanted, fn in ((args.mcap, export_mcap), (args.bag_out, export_rosbag2)):
                if wanted:
                    fn(out, ranges_from=outcome.recording)
        print(f"uwbledger replay: stopped by {stop.reason} after {s['ticks']} of {s['ticks_planned']} ticks; "
              f"every output for those ticks is in {out}", file=sys.stderr)
        return exit_code(stop)
    print(f"{s['ticks']} ticks at {s['rate_hz']:g} Hz from {args.bag} ({s['replay']['duration_s']:g} s recorded), "
          f"ledger {s['ledger']}")
    print(f"  {s['frame']['statement']}")
    moving = s["frame"]["moving"]
    print(f"  {'positions.csv: ' if moving else ''}frame: {s['replay']['alignment']['text']}"
          + (" (one alignment for the whole run: with a moving frame only the relative RMSE measures the "
             "localization)" if moving else ""))
    mocap_nodes = [k for k in s["replay"]["node_body"]]
    for name, v in s["variants"].items():
        ov = " ".join(f"{nid}:{100 * v['nodes'][nid]['overlap']:.1f}" for nid in mocap_nodes)
        ra, rp = v["rmse_active_m"], v["rmse_passive_m"]
        rmse = ("" if moving else f" | RMSE active {'-' if ra is None else f'{ra:.3f}'} m "
                                  f"passive {'-' if rp is None else f'{rp:.3f}'} m")
        print(f"  {name:9s} overlap % (mocap nodes) {ov}{rmse}")
    cal = s["replay"].get("uwb_calibration")
    if cal and "offsets_m" in cal:
        from uwbledger.report.console import calibration_line

        offs = s["replay"].get("node_offsets_m")
        used = ("these per-node offsets (c_i + c_j per range; improved and team chains)" if offs
                else s["replay"]["range_bias_m"])
        print(calibration_line(cal, used=used))
    from uwbledger.report.console import relative_lines

    for line in relative_lines(s.get("relative", {})):
        print(line)
    if "trust" in s:
        from uwbledger.report.trust import trust_line

        print(trust_line(s["trust"]))
    if args.mcap or args.bag_out:
        from uwbledger.ros2.mcap_export import export_mcap, export_rosbag2

        if args.mcap:
            print(f"  wrote {export_mcap(out, ranges_from=outcome.recording)}")
        if args.bag_out:
            print(f"  wrote {export_rosbag2(out, ranges_from=outcome.recording)}")
    print(out)
    return 0
