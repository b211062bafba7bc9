"""Process supervision: start a network's processes from typed specs, find and stop them by pid.

Each process of a network has a :class:`ProcessSpec` in ``processes.json``; its pid is in
``run/NAME.pid`` and its output in its log. A pid is only trusted (or signalled) while its
command line still contains the spec's ``marker``, so a reused pid is never mistaken for it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from .layout import CHAINCODES, READY_TIMEOUT_S, FabricNetworkError, state_dir, write_json
from .ports import port_open


@dataclass(frozen=True)
class ProcessSpec:
    """How to start one process of the network and how to recognise it running."""

    argv: tuple[str, ...]  #: program and arguments
    cwd: Path  #: working directory
    log: Path  #: stdout and stderr are appended here
    ports: tuple[int, ...]  #: 127.0.0.1 ports it listens on once ready
    marker: str  #: a string its command line contains (guards against pid reuse)
    env: Mapping[str, str] = field(default_factory=dict)  #: added to the cleaned parent environment
    netns: str | None = None  #: network namespace to run in (a separate host, see .hosts); None: this one
    address: str = "127.0.0.1"  #: where its ports are probed for readiness

    def to_json(self) -> dict[str, Any]:
        """The ``processes.json`` entry (``netns`` / ``address`` only when not the defaults)."""
        doc: dict[str, Any] = {"argv": list(self.argv), "cwd": str(self.cwd), "env": dict(self.env),
                               "log": str(self.log), "ports": list(self.ports), "marker": self.marker}
        if self.netns is not None:
            doc["netns"] = self.netns
        if self.address != "127.0.0.1":
            doc["address"] = self.address
        return doc

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "ProcessSpec":
        return cls(argv=tuple(d["argv"]), cwd=Path(d["cwd"]), log=Path(d["log"]),
                   ports=tuple(int(p) for p in d["ports"]), marker=str(d["marker"]), env=dict(d.get("env", {})),
                   netns=d.get("netns"), address=str(d.get("address", "127.0.0.1")))

    def command(self) -> list[str]:
        """The argv to execute: inside ``netns`` through ``ip netns exec`` (which execs, keeping the pid)."""
        return (["ip", "netns", "exec", self.netns] if self.netns else []) + list(self.argv)


def clean_env() -> dict[str, str]:
    """The parent environment without Fabric variables that would override generated config."""
    return {
        k: v for k, v in os.environ.items()
        if not k.startswith(("CORE_", "ORDERER_", "FABRIC_CFG_PATH", "FABRIC_LOGGING_SPEC", "CONFIGTX_"))
    }


def read_specs(d: Path) -> dict[str, ProcessSpec]:
    """The process specs of the network in ``d`` (``processes.json``), by process name."""
    path = d / "processes.json"
    if not path.is_file():
        raise FabricNetworkError(f"{path} does not exist: no network was brought up in {d}")
    return {name: ProcessSpec.from_json(spec) for name, spec in json.loads(path.read_text()).items()}


def write_specs(d: Path, specs: dict[str, ProcessSpec]) -> None:
    """Write ``processes.json`` (atomically) so every process can be restarted from it."""
    write_json(d / "processes.json", {name: spec.to_json() for name, spec in specs.items()})


def pid_alive(pid: int, marker: str) -> bool:
    """True if ``pid`` runs and its command line contains ``marker`` (guards against pid reuse)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmdline = f.read().replace(b"\0", b" ").decode(errors="replace")
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    if state == b"Z":
        return False
    return marker in cmdline


def running_pid(d: Path, name: str, spec: ProcessSpec) -> int | None:
    """The pid of ``name`` if it is running (its pid file names a live process with the marker)."""
    pid_file = d / "run" / f"{name}.pid"
    if not pid_file.is_file():
        return None
    try:
        pid = int(pid_file.read_text().strip())
    except ValueError:
        return None
    return pid if pid_alive(pid, spec.marker) else None


def log_tail(path: Path, lines: int = 40) -> str:
    """The last ``lines`` lines of a log, for error messages."""
    if not path.is_file():
        return f"(no log at {path})"
    text = path.read_text(errors="replace").splitlines()
    return "\n".join(text[-lines:])


def _reap(pid: int) -> None:
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        pass


def launch(d: Path, name: str, spec: ProcessSpec, timeout: float = READY_TIMEOUT_S) -> int:
    """Start a process from its spec, record its pid, wait until its ports listen."""
    if running_pid(d, name, spec) is not None:
        raise FabricNetworkError(f"{name} is already running")
    for port in spec.ports:
        if port_open(port, spec.address):
            raise FabricNetworkError(
                f"cannot start {name}: {spec.address}:{port} is already in use by another program "
                "(choose another --port-base)"
            )
    log_path = spec.log
    log_path.parent.mkdir(parents=True, exist_ok=True)
    env = clean_env()
    env.update(spec.env)
    with open(log_path, "ab") as log:
        log.write(f"\n==== {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} starting {name}\n".encode())
        log.flush()
        proc = subprocess.Popen(
            spec.command(), cwd=spec.cwd, env=env, stdin=subprocess.DEVNULL, stdout=log,
            stderr=subprocess.STDOUT, start_new_session=True,
        )
    (d / "run").mkdir(exist_ok=True)
    (d / "run" / f"{name}.pid").write_text(f"{proc.pid}\n")
    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            raise FabricNetworkError(
                f"{name} exited with code {proc.returncode} while starting; last lines of {log_path}:\n"
                f"{log_tail(log_path)}"
            )
        if all(port_open(p, spec.address) for p in spec.ports):
            break
        if time.monotonic() > deadline:
            terminate(proc.pid, spec.marker, kill=True)
            raise FabricNetworkError(
                f"{name} did not listen on {list(spec.ports)} within {timeout:.0f} s; last lines of {log_path}:\n"
                f"{log_tail(log_path)}"
            )
        time.sleep(0.1)
    return proc.pid


def terminate(pid: int, marker: str, kill: bool = False, timeout: float = 15.0) -> None:
    """Signal a process (and its session's process group) and wait until it is gone."""
    if not pid_alive(pid, marker):
        return
    sig = signal.SIGKILL if kill else signal.SIGTERM
    try:
        os.killpg(pid, sig)  # started with start_new_session=True: pgid == pid
    except ProcessLookupError:
        return
    except PermissionError:
        os.kill(pid, sig)
    deadline = time.monotonic() + timeout
    while pid_alive(pid, marker):
        _reap(pid)
        if time.monotonic() > deadline:
            if sig == signal.SIGKILL:
                raise FabricNetworkError(f"pid {pid} survived SIGKILL")
            sig = signal.SIGKILL
            try:
                os.killpg(pid, sig)
            except ProcessLookupError:
                return
            deadline = time.monotonic() + 5.0
        time.sleep(0.05)
    _reap(pid)


def _named_spec(directory: str | os.PathLike[str] | None, name: str) -> tuple[Path, ProcessSpec]:
    """The state directory and the spec of process ``name``; an unknown name is an error naming the known ones."""
    d = state_dir(directory)
    specs = read_specs(d)
    if name not in specs:
        raise FabricNetworkError(f"no process {name!r}; known: {', '.join(specs)}")
    return d, specs[name]


def stop_process(directory: str | os.PathLike[str] | None, name: str, kill: bool = False) -> None:
    """Stop one process of the network by name (``orderer``, ``peer1``..``peer6``,
    ``pathtracking``, ``roleallocation``); ``kill=True`` sends SIGKILL (a crash)."""
    d, spec = _named_spec(directory, name)
    pid = running_pid(d, name, spec)
    if pid is None:
        raise FabricNetworkError(f"{name} is not running")
    terminate(pid, spec.marker, kill=kill)
    (d / "run" / f"{name}.pid").unlink(missing_ok=True)


def start_process(directory: str | os.PathLike[str] | None, name: str) -> int:
    """Start one (stopped) process of the network again; returns its pid once it listens."""
    d, spec = _named_spec(directory, name)
    pid = launch(d, name, spec)
    if name in CHAINCODES:
        update_chaincode_pid(d, name, pid)
    return pid


def update_chaincode_pid(d: Path, name: str, pid: int | None) -> None:
    """Record a chaincode server's pid (None: stopped) in ``network.json``."""
    path = d / "network.json"
    if path.is_file():
        raw = json.loads(path.read_text())
        if name in raw.get("chaincodes", {}):
            raw["chaincodes"][name]["pid"] = pid
            write_json(path, raw)
