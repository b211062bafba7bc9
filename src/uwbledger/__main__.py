"""``python -m uwbledger ...``: the same commands as the ``uwbledger`` console script."""

import sys

from uwbledger.cli import main

if __name__ == "__main__":
    sys.exit(main())
