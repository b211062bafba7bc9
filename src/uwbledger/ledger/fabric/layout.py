"""Names, constants and file layout of the one-machine Fabric network.

Everything here is pure naming: the channel, the organisations and chaincodes,
where the generated material lives in the state directory (:class:`Layout`),
and the one error type of the network code (:class:`FabricNetworkError`).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

from uwbledger.errors import UwbledgerError

CHANNEL = "uwbchannel"
N_ORGS = 6
CHAINCODES = ("pathtracking", "roleallocation", "trust")
CHAINCODE_VERSION = "1.0"
CHAINCODE_SEQUENCE = 1
DOMAIN = "uwbledger.local"
ENDORSEMENT_POLICY = "MAJORITY Endorsement"
ENDORSEMENT_POLICY_REF = "/Channel/Application/Endorsement"
#: Orderer batching tuned for latency: cut a block after this long (or MaxMessageCount txs).
DEFAULT_BATCH_TIMEOUT = "5ms"
DEFAULT_MAX_MESSAGE_COUNT = 6
DEFAULT_PORT_BASE = 17000
DEFAULT_DIR_DISPLAY = "~/.local/state/uwbledger/fabric-network"
CHAINCODE_SERVER_MODULE = "uwbledger.ledger.fabric.chaincode_server"
STATE_MARKER = ".uwbledger-fabric-network"
#: Log level of the orderer and peers: nothing per transaction (at "info" every
#: block and every gateway call is logged, a measurable share of a peer's CPU).
FABRIC_LOGGING_SPEC = os.environ.get("UWBLEDGER_FABRIC_LOGGING_SPEC", "warning")
#: How long a process may take to start listening before up() gives up (seconds).
READY_TIMEOUT_S = 60.0


#: a consortium member's name (organisation or orderer node): a DNS label, since it names the
#: member's domain (``<name>.uwbledger.local``), CA, folder and process names; at most 32 characters
MEMBER_NAME_PATTERN = r"[A-Za-z](?:[A-Za-z0-9-]{0,30}[A-Za-z0-9])?"
_NUMBERED_ORG = re.compile(r"Org([1-9][0-9]{0,3})")


def org_number(name: str) -> int | None:
    """``N`` of an organisation named ``Org<N>`` (the one-machine network's names), else None."""
    m = _NUMBERED_ORG.fullmatch(name)
    return int(m.group(1)) if m else None


def org_sort_key(name: str) -> tuple[int, int, str]:
    """Order of organisations: ``Org1, Org2, .., Org10`` by number, then other names alphabetically."""
    n = org_number(name)
    return (0, n, "") if n is not None else (1, 0, name)


class FabricNetworkError(UwbledgerError, RuntimeError):
    """The network could not be brought up / down / inspected; the message says why."""


class FabricInputError(FabricNetworkError, ValueError):
    """An admin's input is refused before anything is written (a file, a folder, a bundle, an update);
    the one-line message names it. The command line exits 2."""


def input_file(path: str | os.PathLike[str], kind: str, limit: int, what: str) -> Path:
    """``path`` as an admin's input file: FabricInputError unless it is a file of at most ``limit``
    bytes (``kind``: "bundle", "update"; ``what``: the too-large message's "for ..." part)."""
    path = Path(path)
    if not path.is_file():
        raise FabricInputError(f"{path}: no such {kind} file")
    if path.stat().st_size > limit:
        raise FabricInputError(f"{path}: {path.stat().st_size} bytes is too large for {what}")
    return path


def state_dir(directory: str | os.PathLike[str] | None = None) -> Path:
    """Resolve the state directory: argument, ``$UWBLEDGER_FABRIC_DIR``, or the default."""
    if directory:
        return Path(directory).expanduser().resolve()
    env = os.environ.get("UWBLEDGER_FABRIC_DIR")
    if env:
        return Path(env).expanduser().resolve()
    return Path.home() / ".local" / "state" / "uwbledger" / "fabric-network"


class Layout:
    """Paths of the generated material below a network's state directory ``d``."""

    def __init__(self, d: Path) -> None:
        self.d = d
        self.crypto = d / "crypto"
        self.config = d / "config"
        self.channel = d / "channel"
        self.chaincode = d / "chaincode"
        self.logs = d / "logs"
        self.run = d / "run"

    def org_domain(self, i: int) -> str:
        return f"org{i}.{DOMAIN}"

    def peer_host(self, i: int) -> str:
        return f"peer{i}.{self.org_domain(i)}"

    def org_dir(self, i: int) -> Path:
        return self.crypto / "peerOrganizations" / self.org_domain(i)

    def peer_dir(self, i: int) -> Path:
        return self.org_dir(i) / "peers" / self.peer_host(i)

    def user_dir(self, i: int, user: str) -> Path:
        return self.org_dir(i) / "users" / f"{user}@{self.org_domain(i)}"

    @property
    def orderer_org_dir(self) -> Path:
        return self.crypto / "ordererOrganizations" / DOMAIN

    @property
    def orderer_host(self) -> str:
        return f"orderer.{DOMAIN}"

    @property
    def orderer_node_dir(self) -> Path:
        return self.orderer_org_dir / "orderers" / self.orderer_host

    @property
    def orderer_admin_dir(self) -> Path:
        return self.orderer_org_dir / "users" / f"Admin@{DOMAIN}"

    def peer_home(self, i: int) -> Path:
        return self.d / "peers" / f"peer{i}"

    @property
    def orderer_home(self) -> Path:
        return self.d / "orderer"

    @property
    def block(self) -> Path:
        return self.channel / f"{CHANNEL}.block"


def single(directory: Path, pattern: str) -> Path:
    """The one file in ``directory`` matching ``pattern``; anything else is an error."""
    found = sorted(directory.glob(pattern))
    if len(found) != 1:
        raise FabricNetworkError(f"expected exactly one {pattern} in {directory}, found {len(found)}")
    return found[0]


def identity_dict(msp_id: str, user_dir: Path) -> dict[str, str]:
    """An enrolled identity's files as written into ``network.json``."""
    msp = user_dir / "msp"
    return {
        "msp_id": msp_id,
        "msp_dir": str(msp),
        "cert": str(single(msp / "signcerts", "*.pem")),
        "key": str(single(msp / "keystore", "*_sk")),
        "tls_cert": str(user_dir / "tls" / "client.crt"),
        "tls_key": str(user_dir / "tls" / "client.key"),
    }


def write_json(path: Path, data: Any) -> None:
    """Replace ``path`` with ``data`` as JSON (written to a temporary file, then renamed)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False))
    tmp.replace(path)
