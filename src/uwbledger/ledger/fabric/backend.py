"""The Fabric backend of the ledger seam: gateways from a network's ``network.json``.

* :func:`connect` -- a :class:`~uwbledger.ledger.fabric.gateway.FabricGateway`
  for an identity label such as ``"Org1/client"``, to that organisation's peer
  (TLS with the org's TLS CA and the peer's host name).
* :func:`open_fabric_ledger` -- a session with the same surface as the
  embedded ledger's (``.gateway(label)``), used by
  ``uwbledger.ledger.open_ledger("fabric", ...)``.
"""

from __future__ import annotations

import os
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Sequence

from uwbledger.errors import UwbledgerError
from uwbledger.ledger.fabric.gateway import FabricGateway, ReadYourWrites, Timeouts
from uwbledger.ledger.fabric.layout import MEMBER_NAME_PATTERN, org_number, org_sort_key
from uwbledger.ledger.fabric.signing import Identity, Signer

_LABEL_RE = re.compile(rf"({MEMBER_NAME_PATTERN})/(admin|client)")


class FabricBackendError(UwbledgerError, RuntimeError):
    """The Fabric network cannot be used (missing network.json, unknown identity, ...)."""


def _load(network_dir: str | os.PathLike[str] | None):
    from uwbledger.ledger.fabric.network import FabricNetworkError, load_network

    try:
        return load_network(network_dir)
    except FabricNetworkError as exc:
        raise FabricBackendError(str(exc)) from exc


def connect(
    network_dir: str | os.PathLike[str] | None,
    identity: str = "Org1/client",
    *,
    peer_org: str | None = None,
    timeouts: Timeouts = Timeouts(),
    network: Any = None,
) -> FabricGateway:
    """Open a Gateway connection as ``identity`` (``"OrgN/admin"`` or ``"OrgN/client"``).

    By default the gateway peer is the identity's own organisation's peer;
    ``peer_org`` (``"Org3"``) picks another one.
    """
    info = network if network is not None else _load(network_dir)
    m = _LABEL_RE.fullmatch(identity)
    if not m:
        raise FabricBackendError(f"identity {identity!r} must look like 'Org1/client' or 'acme/admin'")
    org_name, role = m.groups()
    if org_name not in info.orgs:
        raise FabricBackendError(f"no organisation {org_name} in {info.dir / 'network.json'} (have {sorted(info.orgs)})")
    org = info.orgs[org_name]
    ident = org.admin if role == "admin" else org.client
    try:
        peer = info.orgs[peer_org].peer if peer_org else org.peer
    except KeyError:
        raise FabricBackendError(f"no organisation {peer_org} to use as gateway peer") from None
    return FabricGateway(
        peer.endpoint,
        identity=Identity.from_files(ident.msp_id, ident.cert),
        signer=Signer.from_file(ident.key),
        tls_root_cert=Path(peer.tls_ca_cert).read_bytes(),
        host_override=peer.host_override,
        identity_name=identity,
        timeouts=timeouts,
    )


POINTER_FILE = "fabric-network.json"
#: The gateway's error while discovery cannot (yet) satisfy the endorsement policy.
NO_PLAN = "no combination of peers can be derived"


def resolve_network_dir(path: str | os.PathLike[str] | None) -> Path:
    """The Fabric state directory for a ledger ``path``.

    ``path`` is either a network state directory (it holds ``network.json``)
    or a run's ledger folder (``<out>/ledger``), in which case the network is
    the one named by ``$UWBLEDGER_FABRIC_DIR`` or the default state directory
    (``uwbledger fabric up`` without ``--dir``).
    """
    from uwbledger.ledger.fabric.network import state_dir

    if path is not None and (Path(path) / "network.json").is_file():
        return Path(path)
    return state_dir(None)


class FabricLedgerSession:
    """A session on a running Fabric network, shaped like the embedded ledger's.

    ``gateway(label)`` returns a (cached) Gateway for ``"OrgN/admin"`` /
    ``"OrgN/client"``; ``identities`` lists the labels; ``close()`` closes the
    connections. The network itself is brought up and down by ``uwbledger
    fabric up/down``, not by the session.

    ``pipelined`` (default): the session's gateways endorse and submit
    ``submit_async`` calls on a shared thread pool, so a tick's record
    transactions (``LedgerClient.record_tick`` submits them all, then waits
    for each status) are endorsed concurrently and share a block; their
    endorse/submit errors are raised by ``get_status`` (see
    :meth:`~uwbledger.ledger.fabric.gateway.FabricContract.submit_async`).
    ``pipelined=False``: every ``submit_async`` returns after Gateway.Submit.
    """

    backend = "fabric"
    #: threads endorsing/submitting concurrently (a tick has 6 record transactions + 1 allocation)
    PIPELINE_THREADS = 8

    def __init__(self, network_dir: str | os.PathLike[str] | None, scenario: Any = None, *, timeouts: Timeouts = Timeouts(),
                 pipelined: bool = True):
        self.info = _load(network_dir)
        self.path = self.info.dir
        self.scenario = scenario
        self.timeouts = timeouts
        self._gateways: dict[str, FabricGateway] = {}
        self._lock = threading.Lock()
        self._executor = (ThreadPoolExecutor(self.PIPELINE_THREADS, thread_name_prefix="fabric-submit")
                          if pipelined else None)
        #: a transaction this session saw committed is visible to its next proposal on any gateway
        self._read_your_writes = ReadYourWrites()

    @property
    def organisations(self) -> list[str]:
        return sorted(self.info.orgs, key=org_sort_key)

    @property
    def identities(self) -> tuple[str, ...]:
        return tuple(f"{org}/{role}" for org in self.organisations for role in ("admin", "client"))

    def gateway(self, label: str = "Org1/client") -> FabricGateway:
        with self._lock:
            gw = self._gateways.get(label)
            if gw is None:
                gw = connect(None, label, timeouts=self.timeouts, network=self.info)
                gw.executor = self._executor
                gw.read_your_writes = self._read_your_writes
                self._gateways[label] = gw
            return gw

    def submit_batch(self, calls: "Sequence[tuple[Any, str, Sequence[str | bytes]]]") -> list[Any]:
        """Endorse ``[(contract, function, args), ...]`` concurrently, then submit them together
        so they share one block (see :func:`uwbledger.ledger.fabric.gateway.submit_batch`).

        ``contract`` is one of this session's contracts (``session.gateway("Org2/client")
        .get_network(CHANNEL).get_contract("pathtracking")``). Returns after every submit, one
        ``PendingCommit`` per call (``get_status()`` waits for its commit and raises its
        endorse/submit error, if any). Needs ``pipelined=True``.
        """
        from uwbledger.ledger.fabric.gateway import submit_batch

        if self._executor is None:
            raise FabricBackendError("submit_batch needs a pipelined session (open_fabric_ledger(..., pipelined=True))")
        return submit_batch(calls, self._executor)

    @property
    def endorse_retries(self) -> int:
        """Re-endorsements after a payload mismatch between lagging peers, over this session's gateways."""
        with self._lock:
            return sum(gw.endorse_retries for gw in self._gateways.values())

    def height(self, org: str = "Org1") -> int:
        """Block height of ``org``'s peer on the channel (via the peer CLI)."""
        from uwbledger.ledger.fabric.network import channel_height

        n = org_number(org)
        return channel_height(self.info.dir, org if n is None else n)

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True)  # in-flight submits finish (nothing half-sent is dropped)
        with self._lock:
            for gw in self._gateways.values():
                gw.close()
            self._gateways.clear()

    def __enter__(self) -> "FabricLedgerSession":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_ready(self, timeout_s: float = 60.0, label: str = "Org1/client") -> None:
        """Wait until the gateway can plan endorsements for both chaincodes.

        Right after ``fabric up`` service discovery may not yet know every
        peer (gossip membership takes a few seconds) and the gateway answers
        "no combination of peers can be derived which satisfy the endorsement
        policy". A read-only proposal is endorsed (never submitted) until that
        stops; raises :class:`FabricBackendError` after ``timeout_s`` seconds.
        """
        from uwbledger.ledger.api import CHANNEL, PATH_TRACKING, ROLE_ALLOCATION, EndorseError

        net = self.gateway(label).get_network(CHANNEL)
        deadline = time.monotonic() + timeout_s
        for cc, fn in ((PATH_TRACKING, "GetNodes"), (ROLE_ALLOCATION, "GetConfig")):
            while True:
                try:
                    net.get_contract(cc).new_proposal(fn).endorse()
                    break
                except EndorseError as exc:
                    if NO_PLAN not in str(exc):
                        break  # the chaincode answered (e.g. no configuration yet): planning works
                    if time.monotonic() > deadline:
                        raise FabricBackendError(
                            f"Fabric network {self.info.dir}: no endorsement plan for {cc} after {timeout_s:.0f} s: {exc}"
                        ) from exc
                time.sleep(0.25)

    # -- set-up for a scenario, as the embedded ledger does at creation -----------------
    def prepare(self, scenario: Any, *, require_fresh: bool = True) -> None:
        """Register the scenario's nodes and role configuration (``Org1/admin`` transactions).

        Like the embedded ledger's creation: ``pathtracking:SetNodes`` with the
        scenario's owners, ``roleallocation:SetConfig`` with its ``[roles]``.
        Each is submitted only if the ledger differs. Raises
        :class:`FabricBackendError` if the network's organisations differ from
        the scenario's, if it registers nodes the scenario does not have, or
        (``require_fresh``) if it already holds role assignments of an earlier
        run -- Fabric state cannot be reset, so a new run needs a new network
        (``uwbledger fabric down --wipe && uwbledger fabric up``).
        """
        import json

        from uwbledger.ledger.api import CHANNEL, PATH_TRACKING, ROLE_ALLOCATION, GatewayError
        from uwbledger.ledger.contracts import canonical_json

        want_orgs = sorted(o.msp_id for o in scenario.orgs)
        have_orgs = sorted(o.msp_id for o in self.info.orgs.values())
        if want_orgs != have_orgs:
            raise FabricBackendError(
                f"Fabric network {self.info.dir} has organisations {have_orgs}, the scenario {scenario.name!r} {want_orgs}")
        first = scenario.orgs[0].name
        net = self.gateway(f"{first}/admin").get_network(CHANNEL)
        path, roles = net.get_contract(PATH_TRACKING), net.get_contract(ROLE_ALLOCATION)
        if require_fresh:
            try:
                latest = json.loads(roles.evaluate_transaction("GetAssignment"))
            except GatewayError:
                latest = None  # "no assignment has been made yet"
            if latest is not None:
                raise FabricBackendError(
                    f"Fabric network {self.info.dir} already holds role assignments (latest tick {latest['tick']}) "
                    "of an earlier run; Fabric state cannot be reset: bring up a fresh network "
                    f"(uwbledger fabric down --wipe --dir {self.info.dir} && uwbledger fabric up --dir {self.info.dir})")
        want_nodes = {str(nd.id): scenario.owner_of(nd.id).msp_id for nd in scenario.nodes}
        have_nodes = json.loads(path.evaluate_transaction("GetNodes"))["nodes"]
        extra = sorted(set(have_nodes) - set(want_nodes), key=int)
        if extra:
            raise FabricBackendError(
                f"Fabric network {self.info.dir} registers node(s) {extra} that scenario {scenario.name!r} does not have; "
                "use a fresh network for this scenario")
        if have_nodes != want_nodes:
            path.submit_transaction("SetNodes", canonical_json({"nodes": want_nodes}))
            self._wait_everywhere(PATH_TRACKING, "GetNodes", lambda v: v.get("nodes") == want_nodes)
        want_cfg = {"k": scenario.k, "always_active": sorted(scenario.always_active), "cost": scenario.cost,
                    "solver": scenario.solver, "hysteresis": float(scenario.hysteresis), "source": "uwb"}
        try:
            have_cfg = json.loads(roles.evaluate_transaction("GetConfig"))
        except GatewayError:
            have_cfg = {}
        if any(have_cfg.get(k) != v for k, v in want_cfg.items()) or have_cfg.get("n") != len(want_nodes):
            roles.submit_transaction("SetConfig", canonical_json(want_cfg))
            self._wait_everywhere(ROLE_ALLOCATION, "GetConfig",
                                  lambda v: all(v.get(k) == w for k, w in want_cfg.items()))

    def _wait_everywhere(self, chaincode: str, function: str, ok: Any, timeout_s: float = 30.0) -> None:
        """Evaluate ``function`` on every organisation's own peer until ``ok(json)`` holds on all.

        A commit status only says the *gateway's* peer committed the block; the
        others deliver it a little later (more so on a loaded machine). Set-up
        transactions must be visible on every peer before the run starts, or
        the first endorsements disagree. Raises :class:`FabricBackendError`
        after ``timeout_s`` seconds.
        """
        import json

        from uwbledger.ledger.api import CHANNEL, GatewayError

        deadline = time.monotonic() + timeout_s
        for org in self.organisations:
            contract = self.gateway(f"{org}/client").get_network(CHANNEL).get_contract(chaincode)
            msp = self.info.orgs[org].msp_id
            while True:
                try:
                    if ok(json.loads(contract.new_proposal(function).evaluate(target_organizations=[msp]))):
                        break
                except GatewayError:
                    pass  # not there yet on this peer
                if time.monotonic() > deadline:
                    raise FabricBackendError(
                        f"Fabric network {self.info.dir}: {chaincode}:{function} not up to date on {org}'s peer "
                        f"after {timeout_s:.0f} s")
                time.sleep(0.05)


def open_fabric_ledger(path: str | os.PathLike[str] | None, scenario: Any = None, *, create: bool = True,
                       require_fresh: bool = True, timeouts: Timeouts = Timeouts(),
                       pipelined: bool = True) -> FabricLedgerSession:
    """A session on a running Fabric network, set up for ``scenario``.

    ``path`` is the network's state directory, or a run's ledger folder: then
    the network is ``$UWBLEDGER_FABRIC_DIR`` / the default state directory,
    and ``path/fabric-network.json`` records which network (and channel) held
    this run's ledger. With ``create`` and a ``scenario``, the scenario's
    nodes and role configuration are put on the ledger (see
    :meth:`FabricLedgerSession.prepare`). Fails loudly
    (:class:`FabricBackendError`) if no network is up there.
    """
    import json

    network_dir = resolve_network_dir(path)
    session = FabricLedgerSession(network_dir, scenario, timeouts=timeouts, pipelined=pipelined)
    try:
        if path is not None and Path(path).resolve() != session.info.dir.resolve():
            Path(path).mkdir(parents=True, exist_ok=True)
            pointer = {"backend": "fabric", "network_dir": str(session.info.dir), "channel": session.info.channel,
                       "fabric_version": session.info.fabric_version,
                       "chaincodes": {n: c.package_id for n, c in session.info.chaincodes.items()}}
            (Path(path) / POINTER_FILE).write_text(json.dumps(pointer, indent=2) + "\n")
        session.wait_ready()
        if create and scenario is not None:
            session.prepare(scenario, require_fresh=require_fresh)
    except BaseException:
        session.close()
        raise
    return session
