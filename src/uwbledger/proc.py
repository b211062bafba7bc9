"""Child Python processes that die with their parent and leave no files behind.

:class:`ChildCall` runs ``module:function(*args)`` in a fresh ``python -c`` child
(not ``multiprocessing``: its "spawn" start re-imports the caller's ``__main__``, and a
fork would copy the Fabric client's gRPC threads in an undefined state). Arguments
and the result travel as pickles through the child's stdin and stdout pipes (our own
child, so the pickles are trusted), so there is no temporary folder to leak when the
parent is killed. The child asks the kernel to SIGKILL it when its parent dies
(Linux ``prctl(PR_SET_PDEATHSIG)``, through ctypes: no library wraps this one call)
and checks its parent is still the one that started it, closing the race where the
parent dies first; elsewhere a watcher thread polls the parent id.
"""

from __future__ import annotations

import ctypes
import importlib
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from typing import Any

_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int) -> None:
    """Make this process end when ``parent_pid`` (the process that started it) ends."""
    armed = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent_pid:  # the parent died before we armed the signal
        os._exit(1)
    if not armed:
        def watch() -> None:
            while os.getppid() == parent_pid:
                time.sleep(0.5)
            os._exit(1)

        threading.Thread(target=watch, name="uwbledger-parent-watch", daemon=True).start()


class ChildCall:
    """``module:function(*args)`` running in a child process; :meth:`result` waits for it."""

    def __init__(self, target: str, *args: Any) -> None:
        payload = pickle.dumps((target, args), protocol=pickle.HIGHEST_PROTOCOL)
        self._proc = subprocess.Popen(
            [sys.executable, "-c", "from uwbledger.proc import _child_main; _child_main()", str(os.getpid())],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self._feeder = threading.Thread(target=self._feed, args=(payload,), name="uwbledger-child-feed", daemon=True)
        self._feeder.start()

    @property
    def pid(self) -> int:
        return self._proc.pid

    def _feed(self, payload: bytes) -> None:
        stdin = self._proc.stdin
        assert stdin is not None
        try:
            stdin.write(payload)
        except OSError:  # the child died first; result() reports it
            pass
        finally:
            try:
                stdin.close()
            except OSError:
                pass

    def _communicate(self) -> tuple[bytes, bytes]:
        self._feeder.join()
        self._proc.stdin = None  # written and closed by the feeder; communicate() must not touch it
        return self._proc.communicate()

    def result(self) -> Any:
        """The function's return value; RuntimeError with the child's stderr if it failed."""
        out, err = self._communicate()
        if self._proc.returncode != 0:
            raise RuntimeError(f"child process {self._proc.args[-1]}->{self._proc.pid} failed "
                               f"(exit {self._proc.returncode}):\n{err.decode(errors='replace')[-4000:]}")
        return pickle.loads(out)

    def kill(self) -> None:
        """End the child if it still runs (no-op after :meth:`result`)."""
        if self._proc.poll() is None:
            self._proc.kill()
        self._communicate()


def _child_main() -> None:
    """Entry of a :class:`ChildCall` child: argv[1] = parent pid; stdin = (target, args) pickle."""
    die_with_parent(int(sys.argv[1]))
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # anything the function prints goes to stderr, not into the result pipe
    target, args = pickle.load(sys.stdin.buffer)
    module, name = target.split(":")
    result = getattr(importlib.import_module(module), name)(*args)
    pickle.dump(result, out, protocol=pickle.HIGHEST_PROTOCOL)
    out.flush()
