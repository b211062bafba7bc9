"""SIGINT / SIGTERM end a command's session at a tick boundary instead of killing it mid-write.

The first signal asks the session to stop (:class:`uwbledger.session.loop.StopRequest`): the
tick under way finishes, the ledger's last tick is made durable and every output is written
for the ticks done. A second signal of either kind ends the process at once (the default
action), for when the first one is not enough. Exit codes follow the shell's convention:
128 + the signal number (130 for SIGINT, 143 for SIGTERM).
"""

from __future__ import annotations

import contextlib
import os
import signal
from typing import Iterator

from uwbledger.session.loop import StopRequest

SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def stop_on_signals(stop: StopRequest) -> Iterator[StopRequest]:
    """While inside, SIGINT and SIGTERM request ``stop`` (main thread only); handlers restored after."""

    def handler(signum: int, frame: object) -> None:
        if stop:  # asked before: give up now
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        stop.request(signal.Signals(signum).name, signum)

    previous = {s: signal.signal(s, handler) for s in SIGNALS}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def exit_code(stop: StopRequest) -> int:
    """128 + the signal number that stopped the session (1 if no signal did)."""
    return 128 + stop.signum if stop.signum is not None else 1
