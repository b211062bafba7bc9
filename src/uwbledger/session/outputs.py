"""What every session does around its loop: refuse a used output folder, open the ledger, check and write.

Shared by the simulated run (:mod:`uwbledger.session.simulated`) and the
replay (:mod:`uwbledger.session.replay`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from uwbledger.errors import UwbledgerError, describe_os_error
from uwbledger.files import FolderLock, OutputError, write_atomic
from uwbledger.ledger.client import LedgerClient
from uwbledger.pipeline.ledger_link import LedgerLink
from uwbledger.pipeline.loop import EstimatorConfig
from uwbledger.report.html import ReportSection, render_report
from uwbledger.report.summary import (RunData, build_summary, write_positions_csv, write_roles_csv,
                                      write_secondary_positions)
from uwbledger.scenario import Scenario

OUTPUT_NAMES = ("summary.json", "positions.csv", "roles.csv", "report.html", "ledger")


class LedgerMismatchError(UwbledgerError, RuntimeError):
    """The roles stored on the ledger differ from the roles the session used."""


def check_out_dir(out_dir: Path) -> None:
    """Refuse a folder that already holds a run's outputs, or a path that cannot be a folder
    (nothing is changed)."""
    for parent in (out_dir, *out_dir.parents):
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"--out {out_dir}: {parent} is a file, not a folder (nothing was changed)")
            break
    for name in OUTPUT_NAMES:
        if (out_dir / name).exists():
            raise FileExistsError(f"{out_dir / name} already exists; choose a new --out folder (nothing was changed)")


def claim_out_dir(out_dir: Path) -> FolderLock:
    """Create ``out_dir`` and hold it for this session (a second session on it gets one line);
    checks again that it holds no earlier outputs. The caller releases the lock at the end."""
    check_out_dir(out_dir)
    lock = FolderLock(out_dir)
    try:
        check_out_dir(out_dir)
        probe = out_dir / ".uwbledger-write-probe"
        try:
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise OutputError(f"--out {out_dir}: cannot write there: {describe_os_error(exc)}") from None
    except BaseException:
        lock.release()
        raise
    return lock


def open_ledger_link(ledger: str, out_dir: Path, scenario: Scenario, primary: EstimatorConfig,
                     latency: dict[str, list[float]], *, trust: Mapping[str, int] | None = None
                     ) -> tuple[LedgerClient | None, LedgerLink | None]:
    """The ledger ``ledger`` ("embedded", "fabric" or "none") at ``out_dir/ledger`` and the primary
    chain's link to it; (None, None) for "none". ``trust``: the consistency check's parameters (the
    defence on, :class:`LedgerLink`). The caller closes the client."""
    if ledger == "none":
        return None, None
    from uwbledger.ledger import open_client

    client = open_client(ledger, out_dir / "ledger", scenario)
    try:
        return client, LedgerLink(client, scenario, primary, latency, trust=trust)
    except BaseException:
        client.close()
        raise


def verify_ledger_roles(link: LedgerLink, node_ids: Sequence[int], alloc: np.ndarray) -> dict:
    """Every tick's roles on the ledger equal what the primary chain used (``alloc`` (T, n) bool); the summary's
    ``ledger_check``. Raises :class:`LedgerMismatchError` naming the first ticks that differ."""
    T = len(alloc)
    stored = link.read_assignments(0, T - 1)
    mismatch = [s for s in range(T) if stored.get(s) != tuple(node_ids[a] for a in np.flatnonzero(alloc[s]))]
    if mismatch:
        raise LedgerMismatchError(f"ledger assignments differ from the run's roles at ticks {mismatch[:10]}")
    return {"assignments_on_ledger": len(stored), "roles_match_ledger": True, "config_on_ledger": link.config}


def check_trust_ledger(trust: bool, ledger: str, instead: str) -> None:
    """ValueError (one line) if the trust defence is asked for without a ledger; ``instead``: the
    option that turns it off, for the message."""
    if trust and ledger == "none":
        raise ValueError("the trust defence needs a ledger (the consistency check runs in its contracts); "
                         f"use --ledger embedded or fabric, or {instead}")


def read_trust_ledger(client: LedgerClient, node_ids: Sequence[int], ticks: int) -> dict:
    """What the trust contract holds after ``ticks`` ticks: its suspect log (``GetSuspectHistory``) and
    each node's flagged ticks (``GetFlags``, in chunks the contract accepts): ``{"log", "flags"}``."""
    from uwbledger.ledger.contracts.trust import MAX_FLAG_RANGE

    flags: dict[str, list[int]] = {}
    for n in node_ids:
        got: list[int] = []
        for a in range(0, ticks, MAX_FLAG_RANGE):
            b = min(ticks - 1, a + MAX_FLAG_RANGE - 1)
            got += [int(f["tick"]) for f in client.trust_query("GetFlags", str(n), str(a), str(b))["flags"]]
        flags[str(n)] = got
    return {"log": client.trust_query("GetSuspectHistory")["log"], "flags": flags}


def write_outputs(out_dir: Path, run: RunData, *, planned: dict[int, list[tuple[float, float]]] | None = None,
                  command: str = "", sections: Sequence[ReportSection] = (),
                  duration_label: str = "simulated") -> dict:
    """Write ``summary.json``, ``positions.csv`` (and ``positions.<chain>.csv`` per secondary chain),
    ``roles.csv`` and ``report.html``; returns the summary."""
    summary = build_summary(run)
    from uwbledger.evaluation.summary import relative_summary
    from uwbledger.report.relative import relative_section

    baseline = summary.pop("baseline_mds", None)  # the same-run baseline, beside the chains' figures
    summary["relative"] = relative_summary(run)
    if baseline is not None:
        summary["relative"]["baseline_mds"] = baseline
    sections = [*sections, relative_section(summary["relative"])]
    write_positions_csv(out_dir / "positions.csv", run)
    write_secondary_positions(out_dir, run)
    write_roles_csv(out_dir / "roles.csv", run)
    html = render_report(run, summary, planned=planned, command=command, sections=sections,
                         duration_label=duration_label)
    # each file whole or not at all (temporary file + rename); summary.json last, so a complete-looking
    # summary never stands beside a missing or truncated report (e.g. on a full disk)
    write_atomic(out_dir / "report.html", html)
    write_atomic(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary
