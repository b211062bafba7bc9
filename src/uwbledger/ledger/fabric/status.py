"""What a running network says about itself: processes, block heights, committed chaincodes."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from .admin import admin_for
from .layout import CHANNEL, N_ORGS, FabricNetworkError, state_dir
from .processes import read_specs, running_pid


def channel_height(directory: str | os.PathLike[str] | None, org: int | str) -> int:
    """Block height of ``uwbchannel`` on organisation ``org``'s peer (N of ``Org<N>``, or its name in a
    consortium's view), via ``peer channel getinfo``."""
    admin = admin_for(directory)
    out = admin.peer(org, "channel", "getinfo", "-c", CHANNEL, timeout=30.0)
    start = out.index("{")
    return int(json.loads(out[start:out.rindex("}") + 1])["height"])


def query_committed(directory: str | os.PathLike[str] | None, name: str, org: int = 1) -> dict[str, Any]:
    """``peer lifecycle chaincode querycommitted --output json`` for chaincode ``name`` on peer ``org``."""
    admin = admin_for(directory)
    out = admin.peer(org, "lifecycle", "chaincode", "querycommitted", "--channelID", CHANNEL,
                     "--name", name, "--output", "json", timeout=30.0)
    return json.loads(out[out.index("{"):out.rindex("}") + 1])


def peer_cli(directory: str | os.PathLike[str] | None, org: int, *args: str, timeout: float = 60.0) -> str:
    """Run ``peer ARGS`` as ``Org<org>`` admin against that org's peer; returns its output."""
    return admin_for(directory).peer(org, *args, timeout=timeout)


def status(directory: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Each process (running? pid) and the block height of ``uwbchannel`` per peer."""
    d = state_dir(directory)
    specs = read_specs(d)
    procs = {}
    for name, spec in specs.items():
        pid = running_pid(d, name, spec)
        procs[name] = {"running": pid is not None, "pid": pid, "log": str(spec.log),
                       "listen": [f"127.0.0.1:{p}" for p in spec.ports], **_cpu_and_rss(pid)}
    heights: dict[str, int | str] = {}
    if (d / "network.json").is_file():
        for i in range(1, N_ORGS + 1):
            name = f"peer{i}"
            if not procs.get(name, {}).get("running"):
                heights[name] = "down"
                continue
            try:
                heights[name] = channel_height(d, i)
            except FabricNetworkError as exc:
                heights[name] = f"error: {str(exc).splitlines()[-1]}"
    return {"dir": str(d), "processes": procs, "heights": heights}


def _cpu_and_rss(pid: int | None) -> dict[str, float]:
    """CPU time used so far (user + system, seconds) and resident memory (MiB) of a process."""
    if pid is None:
        return {}
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        tck = os.sysconf("SC_CLK_TCK")
        page = os.sysconf("SC_PAGE_SIZE")
        return {"cpu_s": (int(fields[11]) + int(fields[12])) / tck, "rss_mib": int(fields[21]) * page / 2**20}
    except (OSError, IndexError, ValueError):
        return {}


def format_status(st: dict[str, Any]) -> str:
    """:func:`status` as the table ``uwbledger fabric status`` prints."""
    lines = [f"network: {st['dir']}"]
    for name, p in st["processes"].items():
        state = f"running (pid {p['pid']})" if p["running"] else "stopped"
        if p["running"] and "cpu_s" in p:
            state += f" cpu {p['cpu_s']:.1f} s, {p['rss_mib']:.0f} MiB"
        h = st["heights"].get(name)
        listen = ",".join(p.get("listen", []))
        lines.append(f"  {name:<15} {state:<44} {listen:<32}" + (f" {CHANNEL} height {h}" if h is not None else ""))
    return "\n".join(lines)
