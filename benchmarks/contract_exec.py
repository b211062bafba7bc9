#!/usr/bin/env python
"""Per-execution CPU cost of the two smart contracts, as one endorsing peer runs them.

Usage (from the project root)::

    .venv/bin/python benchmarks/contract_exec.py [--rounds 40] [--batch 25] [--json]

Method:

* A real embedded ledger is created for ``scenarios/paper.toml`` in a temporary
  directory (6 organisations, 8 nodes, k = 4, exhaustive solver) and a few
  ticks of positions plus one assignment are committed through the ordinary
  gateway (signed, endorsed, ordered, committed to SQLite).
* Then the contracts are executed with
  :func:`uwbledger.ledger.embedded.stub.simulate` against the ledger's
  committed state -- exactly what one endorsing peer does per transaction --
  with the ``Org*/client`` creators: ``RecordPositions`` with 1 position
  (Org2's node 4) and with 3 positions (Org1's nodes 1-3), and
  ``AllocateRoles`` (reads the 8 latest positions through
  ``invoke_chaincode("pathtracking", GetLatestAll)``, runs the exhaustive
  allocator, writes the assignment).
* Every RecordPositions call gets a **fresh payload** (new tick, new t_ms,
  moved positions, new tx id). For AllocateRoles a fresh tick of positions is
  committed before each batch (untimed); within a batch the positions stay the
  same, as for the endorsers of one transaction. The contracts keep no decode
  memo of positions (only of the node registry, keyed by its bytes), so this
  does not flatter them; a memo keyed by the GetLatestAll bytes would hit on
  all but the first call of a batch. Each call's result is checked (writes in
  the read-write set, k active nodes); a rejected call aborts the benchmark
  instead of timing an error path.
* Two parts of AllocateRoles are also timed alone: GetLatestAll (what the
  ``invoke_chaincode`` call executes) and ``uwbledger.roles.allocate`` on the
  same positions with the same options (the allocator, not contract code).
* Figures are CPU time (``time.process_time_ns``) per call: the median over
  ``--rounds`` batches of ``--batch`` calls. Baselines measured in the same
  run: ``json.dumps`` of one position record (sorted keys) and one ECDSA
  P-256 signature of a 1 KiB response (what each endorser adds per
  transaction), both per call; ratios are contract / baseline.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec

from uwbledger.ledger.api import CHANNEL, PATH_TRACKING, ROLE_ALLOCATION, Creator
from uwbledger.ledger.client import encode_positions
from uwbledger.ledger.embedded.ledger import EmbeddedLedger, create_ledger
from uwbledger.ledger.embedded.stub import simulate
from uwbledger.scenario import load_scenario


def _cpu_per_call(fn: Callable[[int], None], rounds: int, batch: int, prepare: Callable[[], None] | None = None
                  ) -> float:
    """Median CPU microseconds per call of ``fn(i)`` over ``rounds`` batches of ``batch`` calls."""
    per_call: list[float] = []
    i = 0
    for _ in range(rounds):
        if prepare is not None:
            prepare()
        t0 = time.process_time_ns()
        for _ in range(batch):
            fn(i)
            i += 1
        per_call.append((time.process_time_ns() - t0) / batch / 1000.0)
    return statistics.median(per_call)


def run(rounds: int, batch: int) -> dict:
    scenario = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml")
    owners: dict[str, list[int]] = {}
    for nd in scenario.nodes:
        owners.setdefault(scenario.owner_of(nd.id).name, []).append(nd.id)
    one_org = next(o for o, ns in owners.items() if len(ns) == 1)
    three_org = next(o for o, ns in owners.items() if len(ns) == 3)
    with tempfile.TemporaryDirectory() as tmp:
        create_ledger(tmp, scenario)
        with EmbeddedLedger(tmp) as ledger:
            contracts = {o.name: ledger.gateway(f"{o.name}/client").get_network().get_contract(PATH_TRACKING)
                         for o in scenario.orgs}
            state = {"tick": 0}

            def commit_tick() -> None:
                """Commit one fresh tick of all 8 positions through the gateway (not timed)."""
                tick = state["tick"] = state["tick"] + 1
                for org, nodes in owners.items():
                    contracts[org].submit_transaction("RecordPositions", encode_positions(
                        tick, 0.2 * tick, "uwb", {n: (0.4 * n + 0.001 * tick, 0.3 * (n % 3), 0.0, 0.9)
                                                  for n in nodes}))
                ledger.flush()

            for _ in range(2):
                commit_tick()
            ledger.gateway("Org1/client").get_network().get_contract(ROLE_ALLOCATION).submit_transaction(
                "AllocateRoles", b"0")
            ledger.flush()
            store, cc = ledger.store, ledger.contracts
            creator = {o.name: Creator(ledger.identity(f"{o.name}/client").msp_id,
                                       ledger.identity(f"{o.name}/client").cert_pem) for o in scenario.orgs}
            ts = (1_800_000_000, 0)

            total = rounds * batch + 20
            tx_ids = [f"{i:064x}" for i in range(total)]

            def record(org: str) -> Callable[[int], None]:
                nodes = owners[org]
                # payloads built before timing (the client's work, not the contract's)
                payloads = [encode_positions(1000 + i, 0.2 * (1000 + i), "uwb", {
                    n: (0.4 * n + 1e-3 * i, 0.3 * (n % 3) - 1e-3 * i, 0.01, 0.95) for n in nodes})
                    for i in range(total)]

                def call(i: int) -> None:
                    result, rw = simulate(store, cc, PATH_TRACKING, "RecordPositions", [payloads[i]],
                                          creator[org], tx_ids[i], ts, CHANNEL)
                    if len(rw.writes) != 2 * len(nodes):
                        raise SystemExit(f"RecordPositions({org}) wrote {len(rw.writes)} keys, expected "
                                         f"{2 * len(nodes)}: {result!r}")
                return call

            ticks = [str(10_000 + i).encode() for i in range(total)]

            def allocate(i: int) -> None:
                result, rw = simulate(store, cc, ROLE_ALLOCATION, "AllocateRoles", [ticks[i]],
                                      creator["Org1"], tx_ids[i], ts, CHANNEL)
                if len(rw.writes) != 2 or len(json.loads(result)["active"]) != scenario.k:
                    raise SystemExit(f"AllocateRoles wrote {len(rw.writes)} keys: {result!r}")

            def latest_all(i: int) -> None:
                simulate(store, cc, PATH_TRACKING, "GetLatestAll", [b"uwb"], creator["Org1"], tx_ids[i], ts, CHANNEL)

            # the allocator alone (uwbledger.roles, not a contract), on the committed positions, as AllocateRoles
            # calls it (exhaustive, always-active frame nodes, previous set given, hysteresis 0)
            import numpy as np

            from uwbledger.roles import allocate as allocate_fn

            doc, _ = simulate(store, cc, PATH_TRACKING, "GetLatestAll", [b"uwb"], creator["Org1"], "x", ts, CHANNEL)
            recs = [e["record"] for e in json.loads(doc)["positions"]]
            pos_m = np.asarray([[r["x_mm"], r["y_mm"], r["z_mm"]] for r in recs], dtype=np.float64) / 1000.0
            always = tuple(nd.id - 1 for nd in scenario.nodes if nd.id in scenario.always_active)
            prev_set = tuple(range(scenario.k))

            def allocator(i: int) -> None:
                allocate_fn(pos_m, scenario.k, cost=scenario.cost, always_active=always, solver=scenario.solver,
                            previous=prev_set, hysteresis=float(scenario.hysteresis))

            rec_one, rec_three = record(one_org), record(three_org)
            # warm-up (imports, set tables, caches of constant things like the creator certificate)
            for i in range(total - 20, total):
                rec_one(i)
                rec_three(i)
                allocate(i)
            rec1 = _cpu_per_call(rec_one, rounds, batch)
            rec3 = _cpu_per_call(rec_three, rounds, batch)
            alloc = _cpu_per_call(allocate, rounds, batch, prepare=commit_tick)
            latest_us = _cpu_per_call(latest_all, rounds, batch)
            allocator(0)
            allocator_us = _cpu_per_call(allocator, rounds, batch)

    # same-run baselines
    sample = {"msp": "Org1MSP", "node": 3, "quality_ppm": 950000, "source": "uwb", "t_ms": 200200,
              "tick": 1001, "tx_id": "ab" * 32, "tx_ts": [1_800_000_000, 0], "x_mm": 1200, "y_mm": -3,
              "z_mm": 10}

    def dumps(i: int) -> None:
        sample["tick"] = i
        json.dumps(sample, sort_keys=True, separators=(",", ":"))

    key = ec.generate_private_key(ec.SECP256R1())
    msg = bytes(range(256)) * 4
    algo = ec.ECDSA(hashes.SHA256())

    def sign(i: int) -> None:
        key.sign(msg, algo)

    dumps_us = _cpu_per_call(dumps, rounds, batch * 4)
    sign_us = _cpu_per_call(sign, rounds, batch)
    out = {
        "rounds": rounds, "batch": batch,
        "record_positions_1_us": round(rec1, 2),
        "record_positions_3_us": round(rec3, 2),
        "allocate_roles_n8_k4_us": round(alloc, 2),
        "of_which_get_latest_all_us": round(latest_us, 2),
        "of_which_roles_allocate_us": round(allocator_us, 2),
        "baseline_json_dumps_record_us": round(dumps_us, 3),
        "baseline_ecdsa_sign_us": round(sign_us, 2),
    }
    for name in ("record_positions_1", "record_positions_3", "allocate_roles_n8_k4"):
        out[f"{name}_vs_json_dumps"] = round(out[f"{name}_us"] / dumps_us, 1)
        out[f"{name}_vs_ecdsa_sign"] = round(out[f"{name}_us"] / sign_us, 2)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=40, help="batches per figure (median taken), default 40")
    ap.add_argument("--batch", type=int, default=25, help="calls per batch, default 25")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.batch < 1:
        ap.error("--rounds and --batch must be >= 1")
    out = run(args.rounds, args.batch)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print("contract execution, CPU per call (median of batches), one endorsing peer, paper scenario")
    for label, key, goal in (("RecordPositions, 1 position ", "record_positions_1", 20.0),
                             ("RecordPositions, 3 positions", "record_positions_3", 20.0),
                             ("AllocateRoles n=8 k=4       ", "allocate_roles_n8_k4", 60.0)):
        us = out[f"{key}_us"]
        print(f"  {label} {us:8.1f} us  ({out[f'{key}_vs_json_dumps']:5.1f}x json.dumps of a record, "
              f"{out[f'{key}_vs_ecdsa_sign']:4.2f}x one ECDSA sign)  goal <= {goal:.0f} us: "
              f"{'met' if us <= goal else 'NOT met'}")
    print(f"    of which: GetLatestAll (pathtracking, via invoke_chaincode) {out['of_which_get_latest_all_us']:.1f} us, "
          f"uwbledger.roles.allocate alone {out['of_which_roles_allocate_us']:.1f} us")
    print(f"  baselines: json.dumps(record) {out['baseline_json_dumps_record_us']:.2f} us, "
          f"ECDSA P-256 sign {out['baseline_ecdsa_sign_us']:.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
