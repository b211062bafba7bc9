"""``uwbledger dwm1001 read PORT [--count N] [--json] [--tlv] [--ros2 DOMAIN --tag-id N --anchor-map HEX:ID,...]``.

Prints ranges from a DWM1001; with ``--ros2`` also publishes them to ROS 2.

Shell mode (default) enters the module's shell and streams ``lec`` reports;
``--tlv`` polls ``dwm_loc_get`` instead. Distances and positions are metres in
the module's anchor frame.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from uwbledger.io.dwm1001 import Dwm1001Error, Dwm1001Shell, Dwm1001Tlv, LocationReport


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="dwm_cmd", required=True, metavar="ACTION")
    r = sub.add_parser("read", help="read and print location reports (ranges to anchors)")
    r.add_argument("port", metavar="PORT", help="serial device (e.g. /dev/ttyACM0) or pyserial URL")
    r.add_argument("--count", type=int, default=10, help="reports to read (0 = until interrupted; default 10)")
    r.add_argument("--json", action="store_true", help="one JSON object per line")
    r.add_argument("--tlv", action="store_true", help="poll dwm_loc_get (TLV API) instead of shell 'lec'")
    r.add_argument("--baud", type=int, default=115200)
    r.add_argument("--timeout", type=float, default=1.0, help="serial read timeout, seconds")
    r.add_argument("--rate", type=float, default=10.0, help="TLV polling rate, Hz")
    r.add_argument("--ros2", type=int, default=None, metavar="DOMAIN",
                   help="also publish each range as sensor_msgs/Range on /uwb/tof/n_<tag>/n_<anchor>/distance "
                        "over DDS (loopback), the topics 'uwbledger replay' and the bridge read")
    r.add_argument("--tag-id", type=int, default=None, help="with --ros2: node id of this module")
    r.add_argument("--ros2-wait", type=float, default=1.0, metavar="S",
                   help="with --ros2: wait up to S seconds for subscribers to be discovered first (default 1)")
    r.add_argument("--anchor-map", default=None, metavar="HEX:ID,...",
                   help="with --ros2: anchor 16-bit ids (hex) to node ids, e.g. 1151:1,0CA8:2")


def parse_anchor_map(text: str) -> dict[int, int]:
    """``"1151:1,0CA8:2"`` -> ``{0x1151: 1, 0x0CA8: 2}``; raises ValueError naming the bad entry."""
    out: dict[int, int] = {}
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        try:
            hex_id, nid = item.split(":")
            aid, node = int(hex_id, 16), int(nid)
        except ValueError:
            raise ValueError(f"--anchor-map entry {item!r} is not HEX:ID") from None
        if not (0 <= aid <= 0xFFFF) or node < 1:
            raise ValueError(f"--anchor-map entry {item!r}: id must be 16-bit hex and node id positive")
        if aid in out:
            raise ValueError(f"--anchor-map: anchor {hex_id} given twice")
        out[aid] = node
    if not out:
        raise ValueError("--anchor-map is empty")
    return out


def _print(rep: LocationReport, as_json: bool) -> None:
    if as_json:
        print(json.dumps(rep.to_json()), flush=True)
        return
    parts = [f"{r.anchor_id:04X}={r.distance_m:.2f}m" for r in rep.ranges]
    pos = "" if rep.position is None else " pos=({:.2f},{:.2f},{:.2f}) q={}".format(*rep.position, rep.quality)
    print(f"{len(rep.ranges)} ranges: " + " ".join(parts) + pos, flush=True)


def main(args: argparse.Namespace) -> int:
    if args.count < 0:
        print("uwbledger dwm1001: --count must be >= 0", file=sys.stderr)
        return 2
    count = None if args.count == 0 else args.count
    publish = None
    if args.ros2 is not None:
        if args.tag_id is None or args.anchor_map is None:
            print("uwbledger dwm1001: --ros2 needs --tag-id and --anchor-map", file=sys.stderr)
            return 2
        try:
            amap = parse_anchor_map(args.anchor_map)
        except ValueError as exc:
            print(f"uwbledger dwm1001: {exc}", file=sys.stderr)
            return 2
        from uwbledger.ros2 import msgs
        from uwbledger.ros2.bridge import Ros2Bridge

        bridge = Ros2Bridge(args.ros2)
        for node in amap.values():
            bridge.writer(f"/uwb/tof/n_{args.tag_id}/n_{node}/distance", msgs.RANGE)
        if not bridge.wait_for_subscribers(max(0.0, args.ros2_wait)):
            print("uwbledger dwm1001: no ROS 2 subscriber yet on some range topics; publishing anyway",
                  file=sys.stderr)
        unknown: set[int] = set()

        def publish(rep: LocationReport) -> None:
            t = time.time()  # host receive time: the module has no clock on this interface
            for r in rep.ranges:
                node = amap.get(r.anchor_id)
                if node is None:
                    if r.anchor_id not in unknown:
                        unknown.add(r.anchor_id)
                        print(f"uwbledger dwm1001: anchor {r.anchor_id:04X} is not in --anchor-map; not published",
                              file=sys.stderr)
                    continue
                bridge.publish(f"/uwb/tof/n_{args.tag_id}/n_{node}/distance", msgs.RANGE,
                               msgs.range_msg(t, f"n_{args.tag_id}", r.distance_m))
    try:
        if args.tlv:
            with Dwm1001Tlv(args.port, baudrate=args.baud, timeout_s=args.timeout) as dev:
                n = 0
                while count is None or n < count:
                    rep = dev.loc_get()
                    _print(rep, args.json)
                    if publish is not None:
                        publish(rep)
                    n += 1
                    time.sleep(1.0 / args.rate)
        else:
            with Dwm1001Shell(args.port, baudrate=args.baud, timeout_s=args.timeout) as dev:
                dev.enter_shell()
                dev.start_lec()
                for rep in dev.reports(count):
                    _print(rep, args.json)
                    if publish is not None:
                        publish(rep)
                if dev.stats.rejected_count:
                    print(f"uwbledger dwm1001: skipped {dev.stats.rejected_count} garbled or unrelated lines",
                          file=sys.stderr)
    except Dwm1001Error as exc:
        print(f"uwbledger dwm1001: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    finally:
        if publish is not None:
            bridge.flush()
            bridge.close()
    return 0
