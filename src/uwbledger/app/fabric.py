"""``uwbledger fabric install | up | down | status | stop | start``, and the consortium members' steps
(``org-init | orderer-init | export | channel-create | join | approve | commit | client-view | consortium-up``,
and for an organisation joining later ``add-org-update | sign-update | submit-update``)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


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

    _add_member_commands(sub, add_dir)

    for name, help_text in (("stop", "stop one process by name (orderer, peer1..peer6, pathtracking, roleallocation)"),
                            ("start", "start one stopped process by name")):
        p = sub.add_parser(name, help=help_text)
        add_dir(p)
        p.add_argument("process")
        if name == "stop":
            p.add_argument("--kill", action="store_true", help="SIGKILL instead of SIGTERM")


def _add_member_commands(sub: "argparse._SubParsersAction[argparse.ArgumentParser]", add_dir: Any) -> None:
    """The steps each consortium member's admin runs on its own host, against its own folder."""
    def member(name: str, help_text: str, kind: str) -> None:
        p = sub.add_parser(name, help=help_text)
        p.add_argument("consortium", help="the consortium description (TOML)")
        p.add_argument(f"--{kind}", required=True, help=f"which {kind} of the consortium this folder is")
        p.add_argument("--dir", required=True, help="the member's own folder (created; must be empty)")
        p.add_argument("--netns", default=None,
                       help="start the processes and tools inside this network namespace (a host of a test bed)")

    member("org-init", "an organisation: its CA, identities, peer and chaincode servers", "org")
    member("orderer-init", "an orderer node: its CA, identities and orderer", "orderer")
    p = sub.add_parser("export", help="write the member's public bundle (certificates, endpoints; no private key)")
    p.add_argument("--dir", required=True, help="the member's folder")
    p.add_argument("--out", required=True, help="bundle file to write (JSON)")
    p = sub.add_parser("channel-create", help="the channel's creator: genesis block from every member's bundle")
    p.add_argument("consortium", help="the consortium description (TOML)")
    p.add_argument("--bundle", action="append", required=True, help="a member's bundle (once per member)")
    p.add_argument("--out", required=True, help="channel folder to write (hand it to every admin)")
    for name, help_text in (("join", "join this member's node (orderer or peer) to the channel"),
                            ("approve", "approve the chaincode definitions as this organisation"),
                            ("commit", "commit the chaincode definitions once every organisation approved")):
        p = sub.add_parser(name, help=help_text)
        p.add_argument("--dir", required=True, help="the member's folder")
        p.add_argument("--channel", required=True, help="the channel folder from channel-create")
    p = sub.add_parser("add-org-update", help="an organisation's admin: the config update adding a new "
                       "organisation from its public bundle (unsigned; each admin then signs it)")
    p.add_argument("--dir", required=True, help="this organisation's folder")
    p.add_argument("--channel", required=True, help="the channel folder")
    p.add_argument("--bundle", required=True, help="the new organisation's bundle (from its 'export')")
    p.add_argument("--out", required=True, help="update file to write (new file; hand it to the signing admins)")
    p = sub.add_parser("sign-update", help="an organisation's admin: check the update, add its signature (in place)")
    p.add_argument("--dir", required=True, help="this organisation's folder (its admin's key signs)")
    p.add_argument("--update", required=True, help="the update file")
    p = sub.add_parser("submit-update", help="an organisation's admin: check, sign and submit the update")
    p.add_argument("--dir", required=True, help="this organisation's folder")
    p.add_argument("--channel", required=True, help="the channel folder")
    p.add_argument("--update", required=True, help="the update file, signed by enough admins")
    p = sub.add_parser("client-view", help="network.json for clients over the given members' folders")
    p.add_argument("--out", required=True, help="folder for network.json (use it as --dir / UWBLEDGER_FABRIC_DIR)")
    p.add_argument("--member", action="append", required=True, help="a member's folder (repeat)")
    p.add_argument("--channel", required=True, help="the channel folder")
    p = sub.add_parser("consortium-up", help="every member of a consortium from its own folder, on this machine")
    p.add_argument("consortium", help="the consortium description (TOML)")
    p.add_argument("--dir", required=True, help="folder for the members' folders, bundles, channel, view")


def _member_main(args: argparse.Namespace) -> int:
    """Run one member step; returns the exit status (errors are raised to :func:`main`)."""
    from pathlib import Path

    from uwbledger.ledger.fabric import member as _m
    from uwbledger.ledger.fabric import multihost as _mh
    from uwbledger.ledger.fabric.consortium import load_consortium

    cmd = args.fabric_command
    if cmd in ("org-init", "orderer-init"):
        c = load_consortium(args.consortium)
        init = _m.init_org if cmd == "org-init" else _m.init_orderer
        m = init(c, args.org if cmd == "org-init" else args.orderer, Path(args.dir), netns=args.netns, say=print)
        print(f"{m.name} initialised in {m.d}")
    elif cmd == "export":
        print(f"bundle written: {_m.write_bundle(Path(args.dir), Path(args.out))}")
    elif cmd == "channel-create":
        ch = _m.create_channel(load_consortium(args.consortium), [Path(b) for b in args.bundle], Path(args.out),
                               say=print)
        print(f"channel folder: {ch.d} (genesis block {ch.block.name})")
    elif cmd in ("join", "approve", "commit"):
        step = {"join": _m.join, "approve": _m.approve, "commit": _m.commit}[cmd]
        step(Path(args.dir), Path(args.channel))
        if cmd == "commit":
            _m.wait_committed(Path(args.dir), Path(args.channel))
        print(f"{cmd}: done")
    elif cmd in ("add-org-update", "sign-update", "submit-update"):
        from uwbledger.ledger.fabric import configupdate as _cu

        if cmd == "add-org-update":
            summary = _cu.propose_member_org(Path(args.dir), Path(args.channel), Path(args.bundle), Path(args.out))
            print(f"update written: {args.out} ({summary.line()})")
        elif cmd == "sign-update":
            print(f"signed: {args.update} ({_cu.sign_member_update(Path(args.dir), Path(args.update)).line()})")
        else:
            summary = _cu.submit_member_update(Path(args.dir), Path(args.channel), Path(args.update))
            print(f"submitted: {summary.line()}")
    elif cmd == "client-view":
        print(f"client view: {_m.client_view(Path(args.out), [Path(p) for p in args.member], Path(args.channel))}")
    elif cmd == "consortium-up":
        cn = _mh.up_consortium(Path(args.dir), load_consortium(args.consortium), say=print)
        print(f"consortium up: {cn.view / 'network.json'}")
    return 0


MEMBER_COMMANDS = ("org-init", "orderer-init", "export", "channel-create", "join", "approve", "commit",
                   "add-org-update", "sign-update", "submit-update", "client-view", "consortium-up")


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
        if cmd in MEMBER_COMMANDS:
            return _member_main(args)
        if cmd == "down" and (directory / "consortium.json").is_file():
            from uwbledger.ledger.fabric import multihost as _mh

            stopped = _mh.down_consortium(directory, wipe=args.wipe)
            print(f"stopped {len(stopped)} process(es) of the consortium's members")
            return 0
        if cmd == "up" and (directory / "member.json").is_file():  # a consortium member's folder: restart it
            from uwbledger.ledger.fabric.member import start_member

            started = start_member(directory)
            print(f"started {len(started)} process(es){': ' + ', '.join(started) if started else ''}")
            return 0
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
    except _net.FabricInputError as exc:  # refused before anything was written
        print(f"uwbledger fabric {cmd}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except _net.FabricNetworkError as exc:
        if cmd == "status" and args.json:  # JSON in every state: no network, a broken one
            print(json.dumps({"dir": str(directory), "network": False, "error": str(exc)}, indent=2))
            return 1
        print(f"uwbledger fabric {cmd}: error: {exc}", file=sys.stderr)
        return 1
    return 0
