"""Command line entry point: ``uwbledger <command> ...``.

This module is deliberately thin. Each command is a module of this package
(the top floor: no other room imports a command), exposing two functions::

    def add_arguments(parser: argparse.ArgumentParser) -> None: ...
    def main(args: argparse.Namespace) -> int: ...

Modules are imported only when their command runs, so a command whose optional
dependencies are missing fails loudly on its own without breaking the others.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import NoReturn, Sequence

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("uwbledger.app.run", "run the paper's experiment (or any scenario) end to end"),
    "replay": ("uwbledger.app.replay", "replay a real ROS 2 recording through localization and role allocation"),
    "ledger": ("uwbledger.app.ledger", "embedded ledger: init, verify, show, history, invoke"),
    "fabric": ("uwbledger.app.fabric", "Hyperledger Fabric network: install, up, down, status"),
    "dwm1001": ("uwbledger.app.dwm1001", "read a Decawave DWM1001 module over its serial port"),
    "export": ("uwbledger.app.export", "write a finished run folder as TUM files (for evo), MCAP or a ROS 2 bag"),
    "demo": ("uwbledger.app.demo", "small core demo: localize a static layout and allocate roles"),
    "ros2": ("uwbledger.app.ros2", "ROS 2 over DDS: run the 5 Hz loop on live ranges, publish positions and roles"),
}

# ``uwbledger bench <what>``: what -> (module, help)
BENCHES: dict[str, tuple[str, str]] = {
    "roles": ("uwbledger.bench.roles", "role allocation latency, baseline vs vectorised vs scalable solvers"),
    "ledger": ("uwbledger.bench.ledger", "submit->commit latency of the ledger backends"),
    "localization": ("uwbledger.bench.localization", "multilateration and TDoA solver latency and accuracy"),
    "pipeline": ("uwbledger.bench.pipeline", "uwbledger run speed: in-process only vs on the embedded ledger"),
}


def _load(module: str):
    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - exercised only on broken installs
        raise SystemExit(
            f"uwbledger: cannot load {module}: {exc}. "
            "Run ./scripts/setup to install every dependency."
        ) from exc


#: Exit codes (README, "Exit codes"): 0 done; 1 the command ran and failed (a check found a
#: problem, the ledger refused, an OS error such as a full disk or a read-only folder); 2 bad
#: input (usage, an option out of its range, a scenario or mapping file); 70 an internal error
#: (a bug: the message says so; UWBLEDGER_DEBUG=1 shows the traceback); 130 interrupted.
EXIT_OK, EXIT_FAILED, EXIT_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 70, 130


class _Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (``uwbledger run: error: ... (see --help)``), exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _version() -> str:
    """The installed distribution's version (pyproject.toml)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("uwbledger")
    except PackageNotFoundError:  # pragma: no cover - running from a tree that was never installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="uwbledger", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"uwbledger {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        p.set_defaults(_module=module, _lazy=True)
    bench = sub.add_parser("bench", help="benchmarks that print their figures")
    bench_sub = bench.add_subparsers(dest="bench", required=True, metavar="WHAT")
    for name, (module, help_text) in BENCHES.items():
        p = bench_sub.add_parser(name, help=help_text)
        p.set_defaults(_module=module, _lazy=True)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``uwbledger ARGV...``; every failure is one line on standard error and an exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    for i, arg in enumerate(argv):
        if any("\udc80" <= c <= "\udcff" for c in arg):  # undecodable bytes, as Python maps them
            shown = arg.encode("utf-8", "surrogateescape").decode("utf-8", "replace")
            print(f"uwbledger: argument {i + 1} ({shown!r}) is not valid UTF-8", file=sys.stderr)
            return EXIT_INPUT
    prog = "uwbledger " + " ".join(argv[:1])
    try:
        return _dispatch(argv)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # noqa: BLE001 - the last line of defence: one line, never a traceback
        code, text = _explain(exc)
        if os.environ.get("UWBLEDGER_DEBUG"):
            raise
        print(f"{prog}: {text}", file=sys.stderr)
        return code


def _explain(exc: BaseException) -> tuple[int, str]:
    """(exit code, one line) for an exception that reached the dispatcher."""
    from uwbledger.errors import UwbledgerError, describe_os_error
    from uwbledger.schema import SchemaError

    first = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, SchemaError):
        return EXIT_INPUT, first
    if isinstance(exc, UwbledgerError):
        return EXIT_FAILED, first
    if isinstance(exc, OSError):
        return EXIT_FAILED, describe_os_error(exc)
    if isinstance(exc, MemoryError):
        return EXIT_FAILED, "out of memory (choose a shorter run or fewer nodes)"
    if isinstance(exc, ValueError):
        return EXIT_INPUT, first
    return EXIT_INTERNAL, (f"internal error: {type(exc).__name__}: {first} (a bug; UWBLEDGER_DEBUG=1 shows "
                           f"the traceback)")


def _dispatch(argv: list[str]) -> int:
    parser = build_parser()
    # Find the command module from the leading words, let it add its own
    # arguments, then parse everything with the full parser (so that
    # ``uwbledger CMD --help`` shows the command's own options).
    words = [a for a in argv if not a.startswith("-")]
    module_name = None
    if words and words[0] in COMMANDS:
        module_name = COMMANDS[words[0]][0]
    elif len(words) > 1 and words[0] == "bench" and words[1] in BENCHES:
        module_name = BENCHES[words[1]][0]
    if module_name is None:
        parser.parse_args(argv)  # prints help or a usage error and exits
        raise SystemExit(2)  # pragma: no cover - parse_args always exits here
    module = _load(module_name)
    # Re-build the chosen sub-parser with the module's own arguments.
    parser = build_parser()
    target = _find_subparser(parser, argv)
    module.add_arguments(target)
    args = parser.parse_args(argv)
    inner = _find_subparser(parser, argv)  # now including the command's own sub-commands (ledger show)
    problem = _bounds_problem(inner, args)
    if problem:
        print(f"{inner.prog}: error: {problem} (see {inner.prog} --help)", file=sys.stderr)
        return EXIT_INPUT
    return int(module.main(args) or 0)


def _bounds_problem(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str | None:
    """The first numeric option of the command outside its range (uwbledger.bounds), or None."""
    from uwbledger.bounds import option_problem

    command = parser.prog.removeprefix("uwbledger ")
    for action in parser._actions:
        if action.type in (int, float):
            flag = action.option_strings[0] if action.option_strings else action.dest
            problem = option_problem(command, action.dest, flag, getattr(args, action.dest, None))
            if problem:
                return problem
    return None


def _find_subparser(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.ArgumentParser:
    """Walk the sub-parser chain along ``argv`` and return the innermost one."""
    current = parser
    for token in argv:
        actions = [a for a in current._actions if isinstance(a, argparse._SubParsersAction)]
        if not actions:
            break
        choices = actions[0].choices
        if token in choices:
            current = choices[token]
    return current


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
