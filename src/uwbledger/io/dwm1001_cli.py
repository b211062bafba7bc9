"""``uwbledger dwm1001 read PORT [--count N] [--json] [--tlv]``: print ranges from a DWM1001.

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
    try:
        if args.tlv:
            with Dwm1001Tlv(args.port, baudrate=args.baud, timeout_s=args.timeout) as dev:
                n = 0
                while count is None or n < count:
                    _print(dev.loc_get(), args.json)
                    n += 1
                    time.sleep(1.0 / args.rate)
        else:
            with Dwm1001Shell(args.port, baudrate=args.baud, timeout_s=args.timeout) as dev:
                dev.enter_shell()
                dev.start_lec()
                for rep in dev.reports(count):
                    _print(rep, args.json)
                if dev.stats.rejected_count:
                    print(f"uwbledger dwm1001: skipped {dev.stats.rejected_count} garbled or unrelated lines",
                          file=sys.stderr)
    except Dwm1001Error as exc:
        print(f"uwbledger dwm1001: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return 0
