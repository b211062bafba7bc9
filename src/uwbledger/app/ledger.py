"""``uwbledger ledger init|verify|show|history|invoke`` -- the embedded ledger from the shell.

- ``init DIR [--scenario FILE] [--policy P]``: organisations, CAs, identities, genesis
  block and deployed contracts (node owners, role configuration) for a scenario
  (default: the paper's layout).
- ``verify DIR``: re-check every block hash, signature, endorsement and the
  replayed state; exit 0 only if everything holds, else name the first bad block.
- ``show DIR [--blocks N]``: channel, organisations, height, latest blocks,
  configuration and latest assignment.
- ``history DIR KEY``: every committed write of a key (``CHAINCODE:KEY``, or just
  ``KEY`` to search both chaincodes).
- ``invoke DIR --identity ORG/USER CHAINCODE FUNCTION [ARGS...] [--evaluate]``:
  submit (default; waits for commit) or evaluate a transaction, like
  ``peer chaincode invoke`` / ``query``; prints the result or the error and
  exits non-zero on rejection.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Callable

from uwbledger.errors import UwbledgerError, describe_os_error
from uwbledger.ledger.api import PATH_TRACKING, ROLE_ALLOCATION, TRUST, GatewayError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="ledger_cmd", required=True, metavar="ACTION")
    p = sub.add_parser("init", help="create organisations, identities and deployed contracts")
    p.add_argument("dir", type=Path)
    p.add_argument("--scenario", default=None, help="scenario TOML file or shipped name (default: paper)")
    p.add_argument("--policy", default="majority", help="endorsement policy: majority (default), all, any or N")
    p = sub.add_parser("verify", help="re-check hashes, signatures, endorsements and state; exit 0 iff valid")
    p.add_argument("dir", type=Path)
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p = sub.add_parser("show", help="summary of the ledger")
    p.add_argument("dir", type=Path)
    p.add_argument("--blocks", type=int, default=5, help="how many of the latest blocks to list")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p = sub.add_parser("history", help="every committed write of a key")
    p.add_argument("dir", type=Path)
    p.add_argument("key", help="CHAINCODE:KEY (e.g. pathtracking:latest/uwb/0000000003) or KEY")
    p.add_argument("--json", action="store_true", help="print the writes as one JSON object")
    p = sub.add_parser("invoke", help="submit (or --evaluate) a transaction as an identity")
    p.add_argument("dir", type=Path)
    p.add_argument("--identity", required=True, help="ORG/USER, e.g. Org1/client")
    p.add_argument("--evaluate", "--query", action="store_true", help="evaluate only (no commit)")
    p.add_argument("chaincode", choices=[PATH_TRACKING, ROLE_ALLOCATION, TRUST])
    p.add_argument("function")
    p.add_argument("args", nargs="*")


def main(args: argparse.Namespace) -> int:
    return {"init": _init, "verify": _verify, "show": _show, "history": _history,
            "invoke": _invoke}[args.ledger_cmd](args)


def _err(msg: str) -> int:
    print(f"uwbledger ledger: {msg}", file=sys.stderr)
    return 1


def _init(args: argparse.Namespace) -> int:
    from uwbledger.ledger.embedded import EmbeddedLedger, create_ledger
    from uwbledger.scenario import load_scenario

    try:
        scenario = load_scenario(args.scenario)
        create_ledger(args.dir, scenario, policy=args.policy)
    except (UwbledgerError, ValueError) as exc:
        return _err(str(exc))
    with EmbeddedLedger(args.dir, readonly=True) as led:
        print(f"created embedded ledger {args.dir} for scenario {scenario.name!r}: channel {led.config.channel}, "
              f"{len(led.config.orgs)} organisations, policy {led.config.policy} "
              f"({led.config.required_endorsements()} endorsements), height {led.height}")
        print("identities: " + ", ".join(led.identities))
    return 0


def _verify(args: argparse.Namespace) -> int:
    from uwbledger.ledger.embedded.verify import verify_ledger

    rep = verify_ledger(args.dir)
    if args.json:  # on stdout whatever the verdict; the exit status still says it
        from dataclasses import asdict

        print(json.dumps({"ledger": str(args.dir), **asdict(rep), "summary": rep.summary()}))
    else:
        print(rep.summary(), file=sys.stdout if rep.ok else sys.stderr)
    return 0 if rep.ok else 1


def _readonly(path: Path):
    """The ledger's database opened read-only (SQLite ``mode=ro``): nothing in it can change."""
    from uwbledger.ledger.embedded.store import DB_NAME, Store

    db = path / DB_NAME
    if not db.is_file():
        raise LedgerCliError(f"{path}: no embedded ledger here")
    return Store(db, readonly=True)


class LedgerCliError(UwbledgerError):
    """A ledger command cannot run; the message says why."""


def _read_command(path: Path, body: Callable[[Any], int]) -> int:
    """Run ``body(store)`` on the read-only database at ``path``; every failure is one line."""
    import sqlite3

    try:
        store = _readonly(path)
    except UwbledgerError as exc:
        return _err(str(exc))
    try:
        return body(store)
    except (sqlite3.Error, ValueError, KeyError, TypeError, IndexError) as exc:
        return _err(f"{path}: not a readable uwbledger ledger ({type(exc).__name__}: {exc})")
    finally:
        store.close()


def _show(args: argparse.Namespace) -> int:
    return _read_command(args.dir, lambda store: _show_store(args, store))


def _show_store(args: argparse.Namespace, store: Any) -> int:
    from uwbledger.ledger.embedded import blocks as B

    height = store.height()
    _, data, _ = store.block(0)
    cfg = B.ChannelConfig.from_json(json.loads(B.unpack_data(data)[0]))
    latest = []
    for number in range(max(0, height - args.blocks), height):
        header, data, meta = store.block(number)
        envs = B.unpack_data(data)
        fns = []
        for env in envs:
            obj = json.loads(env)
            if obj["type"] == "tx":
                p = json.loads(obj["proposal"])
                fns.append(f"{p['chaincode']}:{p['function']}")
            else:
                fns.append("config")
        latest.append({"number": number, "hash": B.block_hash(header),
                       "previous_hash": json.loads(header)["previous_hash"], "transactions": len(envs),
                       "codes": sorted(set(json.loads(meta)["validation"])), "functions": sorted(set(fns))})
    state = {}
    for ns, key, label in ((ROLE_ALLOCATION, "config", "role config"),
                           (PATH_TRACKING, "nodes", "node owners"),
                           (ROLE_ALLOCATION, "assign/latest", "latest assignment")):
        got = store.get(ns, key)
        state[label] = got[0].decode() if got else None
    if args.json:
        print(json.dumps({"ledger": str(args.dir), "channel": cfg.channel, "scenario": cfg.scenario, "height": height,
                          "policy": cfg.policy, "required_endorsements": cfg.required_endorsements(),
                          "chaincodes": list(cfg.chaincodes),
                          "organisations": [{"name": o.name, "msp_id": o.msp_id} for o in cfg.orgs],
                          "latest_blocks": latest,
                          "state": {k: _json_or_text(v) for k, v in state.items()}}))
        return 0
    print(f"ledger {args.dir}: channel {cfg.channel}, scenario {cfg.scenario!r}, height {height}")
    print(f"endorsement policy {cfg.policy} ({cfg.required_endorsements()} of {len(cfg.orgs)} organisations); "
          f"chaincodes {', '.join(cfg.chaincodes)}")
    print("organisations: " + ", ".join(f"{o.name} ({o.msp_id})" for o in cfg.orgs))
    for b in latest:
        print(f"  block {b['number']}: hash {b['hash'][:16]} prev {b['previous_hash'][:16]} "
              f"{b['transactions']} tx {b['codes']} {b['functions']}")
    for label, v in state.items():
        print(f"{label}: {'(none)' if v is None else v}")
    return 0


def _json_or_text(value: str | None) -> Any:
    """A state value as JSON when it is JSON (the contracts' values are), else the text itself."""
    if value is None:
        return None
    try:
        return json.loads(value)
    except ValueError:
        return value


def _history(args: argparse.Namespace) -> int:
    return _read_command(args.dir, lambda store: _history_store(args, store))


def _history_store(args: argparse.Namespace, store: Any) -> int:
    if ":" in args.key and args.key.split(":", 1)[0] in (PATH_TRACKING, ROLE_ALLOCATION):
        targets = [tuple(args.key.split(":", 1))]
    else:
        targets = [(PATH_TRACKING, args.key), (ROLE_ALLOCATION, args.key)]
    writes = []
    for ns, key in targets:
        rows = store.db.execute("SELECT block, txnum, tx_id, ts_s, ts_ns, value FROM history "
                                "WHERE ns=? AND key=? ORDER BY block, txnum", (ns, key)).fetchall()
        writes += [{"chaincode": ns, "key": key, "block": b, "txnum": t, "tx_id": tx, "ts": f"{s}.{n:09d}",
                    "value": bytes(v).decode("utf-8", "replace")} for b, t, tx, s, n, v in rows]
    if not writes:
        return _err(f"key {args.key!r} has no history")
    if args.json:
        print(json.dumps({"ledger": str(args.dir), "key": args.key, "writes": writes}))
        return 0
    for w in writes:
        print(f"{w['chaincode']}:{w['key']} block {w['block']} tx {w['txnum']} {w['tx_id'][:16]} ts {w['ts']} "
              f"{w['value']}")
    return 0


def _invoke(args: argparse.Namespace) -> int:
    from uwbledger.ledger.embedded import EmbeddedLedger, LedgerError
    from uwbledger.ledger.identity import IdentityError

    try:
        with EmbeddedLedger(args.dir, readonly=args.evaluate) as led:
            contract = led.gateway(args.identity).get_network().get_contract(args.chaincode)
            if args.evaluate:
                result = contract.evaluate_transaction(args.function, *args.args)
            else:
                sub = contract.submit_async(args.function, *args.args)
                status = sub.get_status()
                if not status.successful:
                    return _err(f"transaction {status.transaction_id} invalidated at commit: {status.code}")
                print(f"committed tx {status.transaction_id} in block {status.block_number}", file=sys.stderr)
                result = sub.result
    except (GatewayError, LedgerError, IdentityError) as exc:
        return _err(f"rejected: {exc}")
    except UwbledgerError as exc:
        return _err(str(exc))
    except OSError as exc:
        return _err(describe_os_error(exc))
    print(result.decode("utf-8", "replace"))
    return 0
