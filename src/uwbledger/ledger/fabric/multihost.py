"""A whole consortium brought up from per-member folders, each member on its own host.

:func:`up_consortium` runs, for every member, the steps its own admin would run on its
own machine (:mod:`.member`): every organisation and orderer node initialises its
folder (CA, identities, node), exports its public bundle; the channel's creator (the
first organisation) assembles the channel from the bundles; every orderer admin joins
its node; every organisation's admin joins its peer and approves the chaincodes; the
creator commits them; finally a client view (``network.json``) over all folders lets
one process act as every organisation's robots, each connected to its own peer.

:func:`hostnet_consortium` lays a consortium on a :class:`~.hosts.HostNet` (one network
namespace per organisation and per orderer node), which is how the tests make separate
hosts on one machine. Layout of ``d``::

    consortium.toml  consortium.json (members -> folder, namespace)
    members/Org1 .. members/orderer3   bundles/*.json   channel/   view/network.json
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .consortium import Consortium, local_consortium
from .hosts import HostNet, free_subnet
from .layout import STATE_MARKER, FabricNetworkError, write_json
from .lifecycle import down
from .raft import RaftNode
from .member import (approve, client_view, commit, create_channel, init_orderer, init_org, join, new_folder,
                     open_member, wait_committed, write_bundle)

Say = Callable[[str], None]


@dataclass(frozen=True)
class ConsortiumNet:
    """A consortium brought up under ``d``: each member's folder, the channel folder, the client view."""

    d: Path
    consortium: Consortium
    members: dict[str, Path]  #: "Org1" / "orderer2" -> its folder
    netns: dict[str, str | None]  #: member -> its network namespace (None: this one)
    channel_dir: Path
    view: Path  #: folder of the client view's network.json (``open_fabric_ledger(view)``)
    seconds: float  #: wall time of the bring-up

    def raft_nodes(self) -> list[RaftNode]:
        """The orderer nodes, for :func:`~.raft.raft_leader` (who leads, read from their metrics)."""
        return [RaftNode(n.name, self.netns[n.name], n.host, n.port, n.operations_port)
                for n in self.consortium.orderers]

    def process(self, member: str) -> tuple[Path, str]:
        """``(folder, process name)`` of the member's node (``peerN`` / ``ordererN``), for
        :func:`~.processes.stop_process` / :func:`~.processes.start_process`."""
        return self.members[member], open_member(self.members[member]).node_name


def hostnet_consortium(n_orgs: int = 6, n_orderers: int = 3, *, prefix: str | None = None,
                       subnet: str | None = None, extra_hosts: tuple[str, ...] = ()) -> tuple[HostNet, Consortium]:
    """A :class:`HostNet` with hosts ``org1..orgN``, ``orderer1..ordererM`` and ``extra_hosts`` (e.g.
    ``("org7",)`` for an organisation that joins later; not yet created) and the consortium that
    puts each organisation and each orderer node on its own host. ``subnet``: by default the first
    /24 from 10.215.0.0 on that this machine has no route to yet (:func:`~.hosts.free_subnet`)."""
    orgs = [f"org{i}" for i in range(1, n_orgs + 1)]
    orderers = [f"orderer{j}" for j in range(1, n_orderers + 1)]
    net = HostNet(tuple(orgs + orderers + list(extra_hosts)), prefix=prefix or f"uwc{os.getpid() % 10000}",
                  subnet=subnet or free_subnet())
    c = local_consortium({f"Org{i}": net.addresses[f"org{i}"] for i in range(1, n_orgs + 1)}, n_orgs=n_orgs,
                         n_orderers=n_orderers, orderer_hosts={h: net.addresses[h] for h in orderers})
    return net, c


def _parallel(fn: Callable[[str], object], names: list[str]) -> None:
    with ThreadPoolExecutor(max(1, len(names))) as pool:
        list(pool.map(fn, names))


def up_consortium(d: Path, c: Consortium, *, net: HostNet | None = None, fabric_home: Path | None = None,
                  say: Say = lambda _m: None) -> ConsortiumNet:
    """Bring the consortium ``c`` up under ``d``, one folder per member; with ``net``, each member's
    processes and admin tools run in the namespace of its host (``net.netns('org3')`` for ``Org3``,
    ``net.netns('orderer2')`` for ``orderer2``). Raises :class:`FabricNetworkError`; on failure
    every process started is stopped again."""
    t0 = time.monotonic()
    d = new_folder(d, c, STATE_MARKER, "a uwbledger Fabric consortium: one folder per member under members/")
    names = [o.name for o in c.orgs] + [n.name for n in c.orderers]
    members = {n: d / "members" / n for n in names}
    netns = {n: (net.netns(n.lower()) if net is not None else None) for n in names}
    write_json(d / "consortium.json", {"members": {n: str(p) for n, p in members.items()}, "netns": netns})

    def step(msg: str) -> None:
        say(f"[{time.monotonic() - t0:6.1f} s] {msg}")

    try:
        step(f"each member initialises its own folder: {len(c.orgs)} organisations, {len(c.orderers)} orderers")
        org_names = {o.name for o in c.orgs}
        _parallel(lambda n: (init_org if n in org_names else init_orderer)(
            c, n, members[n], netns=netns[n], fabric_home=fabric_home), names)
        bundles = [write_bundle(members[n], d / "bundles" / f"{n}.json") for n in names]
        creator = c.orgs[0].name
        step(f"{creator} assembles {c.channel} from {len(bundles)} public bundles")
        ch = create_channel(c, bundles, d / "channel", fabric_home=fabric_home)
        step("each orderer admin joins its node (channel participation API)")
        _parallel(lambda n: join(members[n], ch.d, fabric_home=fabric_home), [n.name for n in c.orderers])
        step("each organisation's admin joins its peer and approves the chaincodes")
        orgs = [o.name for o in c.orgs]
        _parallel(lambda n: join(members[n], ch.d, fabric_home=fabric_home), orgs)
        _parallel(lambda n: approve(members[n], ch.d, fabric_home=fabric_home), orgs)
        step(f"{creator} commits the chaincodes")
        commit(members[creator], ch.d, fabric_home=fabric_home)
        _parallel(lambda n: wait_committed(members[n], ch.d, fabric_home=fabric_home), orgs)
        view = client_view(d / "view", list(members.values()), ch.d, fabric_home=fabric_home).parent
        step("every organisation's gateway can plan endorsements (discovery)")
        _parallel(lambda n: _wait_discovery(view, n), orgs)
    except BaseException:
        down_consortium(d)
        raise
    seconds = time.monotonic() - t0
    step(f"consortium up ({seconds:.1f} s)")
    return ConsortiumNet(d, c, members, netns, ch.d, view, seconds)


def _wait_discovery(view: Path, org: str) -> None:
    """Until ``org``'s gateway (its own peer) finds enough peers by discovery to endorse."""
    from .backend import FabricLedgerSession

    with FabricLedgerSession(view, pipelined=False) as session:
        session.wait_ready(label=f"{org}/client")


def down_consortium(d: Path, wipe: bool = False) -> list[str]:
    """Stop every member's processes (each folder's ``processes.json``, also of members that
    joined later under ``d/members``); ``wipe`` removes ``d``."""
    d = Path(d)
    stopped: list[str] = []
    path = d / "consortium.json"
    if path.is_file():
        folders = [Path(p) for p in json.loads(path.read_text())["members"].values()]
        # a member that joined the running channel later (a seventh organisation) has its
        # folder beside the others but is not in consortium.json: stop it too
        folders += [p.parent for p in sorted((d / "members").glob("*/processes.json")) if p.parent not in folders]
        with ThreadPoolExecutor(max(1, len(folders))) as pool:
            for names in pool.map(lambda p: down(p) if (p / "processes.json").is_file() else [], folders):
                stopped += names
    if wipe and d.exists():
        import shutil

        if not (d / STATE_MARKER).exists():
            raise FabricNetworkError(f"refusing to remove {d}: it is not a uwbledger Fabric consortium folder")
        shutil.rmtree(d)
    return stopped
