"""The ``uwbledger`` console script's entry; the commands are in :mod:`uwbledger.app`."""

from uwbledger.app.cli import BENCHES, COMMANDS, build_parser, main

__all__ = ["BENCHES", "COMMANDS", "build_parser", "main"]

if __name__ == "__main__":  # pragma: no cover - ``python -m uwbledger.cli``
    import sys

    sys.exit(main())
