"""Check that a change of code left the results of ``uwbledger run`` / ``replay`` unchanged.

Usage::

    python benchmarks/compare_outputs.py run OUT [--bag BAG]   # the three reference runs into OUT/{paper,swarm50,shortbag}
    python benchmarks/compare_outputs.py compare A B           # compare two such folders (or two run folders)

The reference runs: ``uwbledger run`` (paper scenario, seed 7, 600 s),
``uwbledger run scenarios/swarm-50.toml --duration 30`` and the replay of the
TIERS short bag with ``examples/tiers-shortbag.toml`` (skipped when the bag is
not given or absent). ``compare`` requires ``positions.csv`` and ``roles.csv``
to be byte-identical and ``summary.json`` to be byte-identical after removing
the fields that time the run (wall-clock and CPU durations, which differ from
run to run: :data:`TIMING_KEYS`); it prints one line per file and exits 1 on
any difference.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

#: summary.json keys (at any depth) whose values are measured durations
TIMING_KEYS = ("latency_ms", "main_process_cpu", "wall_s", "secondary_chains_wait_s")
RUNS = {
    "paper": ["run", "--quiet"],
    "swarm50": ["run", "scenarios/swarm-50.toml", "--duration", "30", "--quiet"],
}


def strip_timing(x: Any) -> Any:
    """``x`` without the :data:`TIMING_KEYS` entries of any dictionary in it."""
    if isinstance(x, dict):
        return {k: strip_timing(v) for k, v in x.items() if k not in TIMING_KEYS}
    if isinstance(x, list):
        return [strip_timing(v) for v in x]
    return x


def compare_run(a: Path, b: Path) -> list[str]:
    """Differences between two run folders (empty: identical as defined above)."""
    bad = []
    for name in ("positions.csv", "roles.csv"):
        if (a / name).read_bytes() != (b / name).read_bytes():
            bad.append(f"{name} differs")
    sa, sb = (strip_timing(json.loads((d / "summary.json").read_text())) for d in (a, b))
    ja, jb = (json.dumps(s, indent=2).encode() for s in (sa, sb))
    if ja != jb:
        keys = sorted(k for k in set(sa) | set(sb) if k not in sa or k not in sb or sa[k] != sb[k])
        bad.append(f"summary.json (timing removed) differs: keys {keys}")
    return bad


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("out", type=Path)
    r.add_argument("--bag", type=Path, default=None, help="the TIERS short bag folder")
    r.add_argument("--uwbledger", default=str(Path(sys.executable).with_name("uwbledger")))
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = ap.parse_args()
    if args.cmd == "run":
        runs = dict(RUNS)
        if args.bag is not None and args.bag.exists():
            runs["shortbag"] = ["replay", str(args.bag), "--mapping", "examples/tiers-shortbag.toml"]
        for name, argv in runs.items():
            subprocess.run([args.uwbledger, *argv, "--out", str(args.out / name)], check=True,
                           stdout=subprocess.DEVNULL)
            print(f"wrote {args.out / name}")
        return 0
    pairs = [(args.a, args.b)] if (args.a / "summary.json").exists() else [
        (args.a / d.name, d) for d in sorted(args.b.iterdir()) if (d / "summary.json").exists()]
    failed = False
    for a, b in pairs:
        bad = compare_run(a, b)
        failed |= bool(bad)
        print(f"{b.name}: " + ("identical (summary.json without timing fields; CSVs byte for byte)" if not bad
                               else "; ".join(bad)))
    return 1 if failed or not pairs else 0


if __name__ == "__main__":
    sys.exit(main())
