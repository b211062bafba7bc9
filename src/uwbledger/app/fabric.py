"""``uwbledger fabric install | up | down | status | stop | start``."""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from uwbledger.ledger.fabric import network as _net
    from uwbledger.ledger.fabric import source as _source

    sub = parser.add_subparsers(dest="fabric_command", required=True, metavar="ACTION")

    p = sub.add_parser("install", help="build Fabric v2.5 binaries from source (cached)")
    p.add_argument("--force", action="store_true", help="rebuild even if cached")
    p.add_argument(
        "--source", metavar="PATH", default=None,
        help=f"build offline from the release's source archive ({_source.FABRIC_ARCHIVE_NAME}) or an unpacked "
             f"tree, verified first (default: ${_source.SOURCE_ENV}, else Fabric's Go module)")

    def add_dir(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--dir", default=None,
            help=f"network state directory (default: $UWBLEDGER_FABRIC_DIR or {_net.DEFAULT_DIR_DISPLAY})",
        )

    p = sub.add_parser("up", help="bring the 6-org network up (or restart a stopped one)")
    add_dir(p)
    p.add_argument("--port-base", type=int, default=None,
                   help="port block base (default 17000: orderer 17050, peers 17151..17651, chaincode servers 17900+)")
    p.add_argument("--batch-timeout", default=_net.DEFAULT_BATCH_TIMEOUT,
                   help="orderer BatchTimeout (default %(default)s)")
    p.add_argument("--max-message-count", type=int, default=_net.DEFAULT_MAX_MESSAGE_COUNT,
                   help="orderer BatchSize.MaxMessageCount (default %(default)s)")
    p.add_argument("--no-chaincode-servers", action="store_true",
                   help="install/approve/commit the chaincodes but do not start their Python servers")
    p.add_argument("--no-chaincode-tls", action="store_true",
                   help="plain TCP (loopback) between peers and chaincode servers instead of mutual TLS")

    p = sub.add_parser("down", help="stop every process the network started")
    add_dir(p)
    p.add_argument("--wipe", action="store_true", help="also remove the state directory")

    p = sub.add_parser("status", help="processes and block height per peer")
    add_dir(p)
    p.add_argument("--json", action="store_true", help="print JSON")

    for name, help_text in (("stop", "stop one process by name (orderer, peer1..peer6, pathtracking, roleallocation)"),
                            ("start", "start one stopped process by name")):
        p = sub.add_parser(name, help=help_text)
        add_dir(p)
        p.add_argument("process")
        if name == "stop":
            p.add_argument("--kill", action="store_true", help="SIGKILL instead of SIGTERM")


def main(args: argparse.Namespace) -> int:
    from uwbledger.ledger.fabric import install as _install
    from uwbledger.ledger.fabric import network as _net

    cmd = args.fabric_command
    if cmd == "install":
        try:
            _install.install(force=args.force, source=args.source)
        except _install.InstallError as exc:
            print(f"uwbledger fabric install: error: {exc}", file=sys.stderr)
            return 1
        return 0
    directory = _net.state_dir(getattr(args, "dir", None))
    try:
        if cmd == "up":
            info = _net.up(
                directory, port_base=args.port_base, batch_timeout=args.batch_timeout,
                max_message_count=args.max_message_count,
                chaincode_servers=not args.no_chaincode_servers, chaincode_tls=not args.no_chaincode_tls,
                log=print,
            )
            print(f"network up: {info.dir / 'network.json'}")
        elif cmd == "down":
            stopped = _net.down(directory, wipe=args.wipe)
            print(f"stopped {len(stopped)} process(es){': ' + ', '.join(stopped) if stopped else ''}")
            if args.wipe:
                print(f"removed {directory}")
        elif cmd == "status":
            st = _net.status(directory)
            if args.json:
                print(json.dumps(st, indent=2))
            else:
                print(_net.format_status(st))
        elif cmd == "stop":
            _net.stop_process(directory, args.process, kill=args.kill)
            print(f"stopped {args.process}")
        elif cmd == "start":
            pid = _net.start_process(directory, args.process)
            print(f"started {args.process} (pid {pid})")
    except _install.InstallError as exc:
        print(f"uwbledger fabric {cmd}: error: {exc}", file=sys.stderr)
        return 1
    except _net.FabricNetworkError as exc:
        if cmd == "status" and args.json:  # JSON in every state: no network, a broken one
            print(json.dumps({"dir": str(directory), "network": False, "error": str(exc)}, indent=2))
            return 1
        print(f"uwbledger fabric {cmd}: error: {exc}", file=sys.stderr)
        return 1
    return 0
