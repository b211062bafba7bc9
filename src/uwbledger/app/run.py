"""``uwbledger run [SCENARIO] [--ledger embedded|fabric] [--out DIR] [--seed N] [--duration S]``.

Runs a scenario (default: the paper's experiment, 600 s simulated) through the
5 Hz loop of Algorithm 1 and writes ``summary.json``, ``positions.csv``,
``roles.csv``, ``report.html`` and the ledger into ``DIR`` (default
``runs/<scenario>-<UTC timestamp>`` under the current directory).
"""

from __future__ import annotations

import argparse
import contextlib
import shlex
import sys
from pathlib import Path
from typing import Any

from uwbledger.app.viewers import default_out_dir, viewer_sinks


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default="paper",
                        help="scenario TOML file or shipped scenario name (default: paper)")
    parser.add_argument("--ledger", choices=("embedded", "fabric", "none"), default="embedded",
                        help="ledger backend for positions and roles (default: embedded; 'none' runs in-process only)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: runs/<scenario>-<UTC time>)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="simulated seconds (default: the scenario's duration_s)")
    parser.add_argument("--variants", default=None,
                        help="comma-separated UWB chains, primary first: improved, paper, improved-crlb, team "
                             "(default: improved,paper when the frame nodes are fixed; team,improved when the "
                             "frame moves with the team, i.e. a frame node is not fixed)")
    parser.add_argument("--hysteresis", type=float, default=0.0,
                        help="relative cost hysteresis of the improved chains' allocation, in [0, 1) (default 0: "
                             "measured best for agreement with the reference)")
    parser.add_argument("--calibration-s", type=float, default=None, metavar="S",
                        help="static all-pairs ranging session before the run from which the improved chains "
                             "calibrate per-node range offsets (default: 3 rounds of all n(n-1)/2 pairs, at least "
                             "2 s: 2 s at n = 8, 18.4 s at n = 50; 0: subtract the radio's constant bias)")
    parser.add_argument("--motion-prior", type=float, default=0.1, metavar="M",
                        help="improved chains: constant-position prior per tick, metres (default 0.1; 0: none)")
    parser.add_argument("--trust", action=argparse.BooleanOptionalAction, default=None,
                        help="the ledger's consistency check between owners (ranges recorded with positions, "
                             "suspects never active nor used as anchors; docs/trust.md); default: on for a "
                             "scenario with an [adversary], off otherwise; --no-trust turns it off")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--realtime", action="store_true",
                        help="pace the loop to the scenario's loop_hz of wall time, as a live team runs, and say so "
                             "if it cannot keep up (summary.json tick_time has the tick figures either way)")
    parser.add_argument("--mcap", action="store_true",
                        help="also write DIR/run.mcap (ROS 2 messages for Foxglove; uwbledger.ros2.mcap_export)")
    parser.add_argument("--bag-out", action="store_true", help="also write a ROS 2 bag folder DIR/rosbag2 (sqlite3)")
    parser.add_argument("--live", nargs="?", const=8765, type=int, default=None, metavar="PORT",
                        help="serve a Foxglove WebSocket on 127.0.0.1:PORT (default 8765) with the nodes coloured "
                             "by role, updated every tick (uwbledger.ros2.foxglove_live); the run is paced at "
                             "--live-speed x real time, i.e. 5 Hz by default")
    parser.add_argument("--live-speed", type=float, default=1.0, metavar="X",
                        help="with --live: simulated seconds per wall second (default 1 = real time)")
    parser.add_argument("--ros2", type=int, default=None, metavar="DOMAIN",
                        help="publish positions and roles to ROS 2 over DDS on this domain id, loopback only "
                             "(uwbledger.ros2.bridge; topics /uwbledger/n_<id>/pose|reference, /uwbledger/roles)")


def _sinks(args: argparse.Namespace, scenario, ticks: int, stack: contextlib.ExitStack) -> tuple[list, Any]:
    """The sinks the flags ask for (progress bar, Foxglove view, ROS 2 bridge, range capture); the
    resources they hold are closed by ``stack``. Returns (sinks, range capture or None)."""
    from uwbledger.session.sinks import CallbackSink, RangeCapture

    sinks: list = []
    pace = args.live_speed if args.live is not None else (1.0 if args.realtime else None)
    sinks += viewer_sinks(stack, scenario.node_ids, live_port=args.live, ros2_domain=args.ros2,
                          pace=pace, ros2_wait_s=1.0, warn=_warn)
    capture = None
    if args.mcap or args.bag_out:  # keep the ranges for the export
        capture = RangeCapture()
        sinks.append(capture)
    if not args.quiet and sys.stderr.isatty():  # last, so that no set-up line lands inside the bar
        from tqdm import tqdm

        bar = stack.enter_context(tqdm(total=ticks, unit="tick", desc=f"{scenario.name} ({args.ledger})",
                                       file=sys.stderr))
        sinks.append(CallbackSink(lambda tick: bar.update(1)))
    return sinks, capture


def _warn(line: str) -> None:
    from tqdm import tqdm

    tqdm.write(f"uwbledger run: {line}", file=sys.stderr)  # above a progress bar, never inside it


def _print_summary(s: dict, scenario) -> None:
    robots = [nid for nid in s["nodes"] if int(nid) not in scenario.always_active]
    print(f"{s['ticks']} ticks ({s['simulated_s']:g} s simulated) in {s['wall_s']:.1f} s wall "
          f"({s['simulated_s'] / max(s['wall_s'], 1e-9):.1f}x real time), ledger {s['ledger']}")
    if s.get("frame"):
        print(f"  {s['frame']['statement']}")
    mc = s.get("main_process_cpu")
    if mc:
        pt = mc["per_tick_ms"]
        print(f"  main-thread CPU per tick: {mc['non_ledger_per_tick_ms']:.2f} ms without the ledger calls "
              f"(measurements {pt['simulate_measurements']:.2f}, chains {pt['uwb_chains_in_process']:.2f}, "
              f"reference {pt['reference_allocation']:.2f}, other {pt['loop_other']:.2f}), "
              f"ledger calls {pt['ledger_calls']:.2f} ms; set-up {mc['setup_s']:.2f} s")
    tt = s.get("tick_time")
    if tt:
        paced = tt.get("paced")
        pace = (f"; paced at {paced['speed']:g}x: {'kept up' if paced['kept_up'] else 'could NOT keep up'} "
                f"({paced['late_ticks']} late ticks, max lag {paced['max_lag_ms']:.0f} ms)" if paced else "")
        print(f"  tick time p50 {tt['wall_p50_ms']:.1f} ms, p99 {tt['wall_p99_ms']:.1f} ms wall (CPU p50 "
              f"{tt['cpu_p50_ms']:.1f}, p99 {tt['cpu_p99_ms']:.1f} ms); {tt['over_period']} of {tt['ticks']} ticks "
              f"over {tt['period_ms']:.0f} ms{pace}")
    if "trust" in s:
        from uwbledger.report.trust import trust_line

        print(trust_line(s["trust"]))
    from uwbledger.report.console import chain_lines

    for line in chain_lines(s, robots):  # robots listed up to 12, aggregated past that
        print(line)
    from uwbledger.report.console import calibration_line, relative_lines

    for line in relative_lines(s.get("relative", {})):
        print(line)
    if s.get("uwb_calibration"):
        print(calibration_line(s["uwb_calibration"], used=s["uwb_calibration"]["used_by_chains"]))


def main(args: argparse.Namespace) -> int:
    from uwbledger.scenario import ScenarioError, load_scenario
    from uwbledger.session.simulated import run_experiment

    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"uwbledger run: {exc}", file=sys.stderr)
        return 2
    if args.duration is not None and not (args.duration > 0):
        print(f"uwbledger run: --duration must be a positive number of seconds, got {args.duration}", file=sys.stderr)
        return 2
    if args.live is not None and not args.live_speed > 0:
        print(f"uwbledger run: --live-speed must be positive, got {args.live_speed}", file=sys.stderr)
        return 2
    out = args.out if args.out is not None else default_out_dir(scenario.name)
    variants = None if args.variants is None else tuple(v.strip() for v in args.variants.split(",") if v.strip())
    duration = scenario.duration_s if args.duration is None else args.duration
    command = "uwbledger run " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 1 else ""
    from uwbledger.app.stopping import exit_code, stop_on_signals
    from uwbledger.session.loop import StopRequest
    from uwbledger.session.simulated import StoppedError

    stop = StopRequest()
    try:
        with stop_on_signals(stop), contextlib.ExitStack() as stack:
            sinks, capture = _sinks(args, scenario, int(round(duration * scenario.loop_hz)), stack)
            outcome = run_experiment(scenario, out, ledger=args.ledger, seed=args.seed, duration_s=args.duration,
                                     variants=variants, hysteresis=args.hysteresis,
                                     calibration_s=args.calibration_s, motion_prior_m=args.motion_prior,
                                     sinks=sinks, command=command.strip(), stop=stop,
                                     trust=args.trust)
    except StoppedError as exc:
        print(f"uwbledger run: {exc}", file=sys.stderr)
        return exit_code(stop)
    except (ValueError, FileExistsError) as exc:
        print(f"uwbledger run: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # ledger unavailable or a ledger/pipeline consistency check failed
        print(f"uwbledger run: FAILED: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    if capture is not None:  # MCAP / ROS 2 bag built from the run's files + its ranges
        from uwbledger.ros2.mcap_export import export_mcap, export_rosbag2

        rec = capture.recording()
        written = ([export_mcap(outcome.out_dir, ranges_from=rec)] if args.mcap else []) + \
                  ([export_rosbag2(outcome.out_dir, ranges_from=rec)] if args.bag_out else [])
        for path in written if not stop else []:
            print(f"wrote {path}", file=sys.stderr)
    s = outcome.summary
    if stop:  # one line: what stopped it, how far it got, where everything is
        print(f"uwbledger run: stopped by {stop.reason} after {s['ticks']} of {s['ticks_planned']} ticks; "
              f"every output for those ticks is in {outcome.out_dir}", file=sys.stderr)
        return exit_code(stop)
    _print_summary(s, scenario)
    print(outcome.out_dir)
    return 0
