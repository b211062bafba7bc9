"""``uwbledger ros2 live --mapping FILE [--domain N] [--duration S] [--ticks N] [--range-bias M]``.

Subscribes to UWB ranges on ROS 2 (``/uwb/tof/n_<i>/n_<j>/distance``,
``sensor_msgs/Range``) over DDS, runs the 5 Hz loop on them
(:class:`uwbledger.session.live.LiveLoop`) and publishes estimates
(``/uwbledger/n_<id>/pose``, UWB frame) and roles (``/uwbledger/roles``).
Loopback only unless ``--lan`` (then ``CYCLONEDDS_URI`` decides).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="ros2_cmd", required=True, metavar="ACTION")
    p = sub.add_parser("live", help="run the 5 Hz loop on ranges received over ROS 2 and publish the results")
    p.add_argument("--mapping", required=True, help="mapping TOML (nodes, fixed nodes, roles), e.g. examples/tiers-shortbag.toml")
    p.add_argument("--domain", type=int, default=0, help="DDS domain id (ROS_DOMAIN_ID), default 0")
    p.add_argument("--duration", type=float, default=0.0, help="stop after S wall seconds (0 = until Ctrl-C)")
    p.add_argument("--ticks", type=int, default=0, help="stop after N ticks (0 = no limit)")
    p.add_argument("--range-bias", type=float, default=None, metavar="M",
                   help="constant range bias to subtract, metres (needed when the mapping says \"mocap\")")
    p.add_argument("--variant", choices=("improved", "paper"), default="improved")
    p.add_argument("--lan", action="store_true", help="use CYCLONEDDS_URI instead of the loopback-only config")
    p.add_argument("--foxglove", type=int, default=None, metavar="PORT",
                   help="also serve a Foxglove live view on ws://127.0.0.1:PORT (as run --live; 0 = any free port)")


def main(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from uwbledger.io.mapping import MappingError, load_mapping
    from uwbledger.ros2.bridge import Ros2Bridge
    from uwbledger.session.live import LiveLoop

    try:
        mp = load_mapping(args.mapping)
    except MappingError as exc:
        print(f"uwbledger ros2: {exc}", file=sys.stderr)
        return 2
    if args.range_bias is not None:
        mp = replace(mp, range_bias_m=float(args.range_bias), range_bias_from_mocap=False, range_bias_from_uwb=False)
    if mp.range_bias_from_mocap or mp.range_bias_from_uwb:
        what = "against mocap, which a live run has not" if mp.range_bias_from_mocap else \
            "from the whole recording's ranges, which a live run has not yet"
        print(f"uwbledger ros2: the mapping calibrates the bias {what}: pass --range-bias M", file=sys.stderr)
        return 2
    if args.duration < 0 or args.ticks < 0:
        print("uwbledger ros2: --duration and --ticks must be >= 0", file=sys.stderr)
        return 2
    from uwbledger.app.stopping import exit_code, stop_on_signals
    from uwbledger.session.loop import StopRequest

    stop = StopRequest()
    with stop_on_signals(stop), contextlib.ExitStack() as stack:
        bridge = stack.enter_context(Ros2Bridge(args.domain, config=None if args.lan else "loopback"))
        from uwbledger.app.viewers import viewer_sinks

        # Foxglove live view as run --live (the live loop publishes to ROS 2 itself)
        sinks = viewer_sinks(stack, mp.node_ids, live_port=args.foxglove, ros2_domain=None)
        try:
            loop = LiveLoop(mp, bridge, variant=args.variant, sinks=sinks)
        except ValueError as exc:
            print(f"uwbledger ros2: {exc}", file=sys.stderr)
            return 2
        print(f"listening for ranges of nodes {list(mp.node_ids)} on DDS domain {args.domain}", file=sys.stderr,
              flush=True)
        t_end = time.monotonic() + args.duration if args.duration else None
        while (t_end is None or time.monotonic() < t_end) and not (args.ticks and loop.tick >= args.ticks) \
                and not stop:  # a signal ends the loop between ticks
            ran = loop.poll()
            for res in loop.results[len(loop.results) - ran:] if ran else ():
                ct = res.chains[loop.chain.cfg.name]
                print(f"tick {res.tick} t={res.t:.2f} active {list(ct.next_active)}", flush=True)
            time.sleep(0.02)
        bridge.flush()
    if stop:
        print(f"uwbledger ros2: stopped by {stop.reason} after {loop.tick} ticks", file=sys.stderr)
        return exit_code(stop)
    print(f"{loop.tick} ticks", file=sys.stderr)
    return 0
