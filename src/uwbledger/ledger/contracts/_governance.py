"""Team governance in the contracts: team-wide changes need a majority of the organisations.

The node registry (``pathtracking:SetNodes``), the role configuration
(``roleallocation:SetConfig``) and the trust check's parameters (``trust:SetConfig``)
belong to the whole team. Once set, they change only by a proposal that the admins of a
majority of the node-owning organisations approve, each approval a transaction of its own:

- ``Propose(function, argument)`` (an admin of a node-owning organisation): the change is
  checked now, exactly as the function would check it (a dry run whose writes are dropped),
  and stored as ``proposal/<tx id>`` with the proposer's approval;
- ``Approve(proposal id)`` (an admin of another node-owning organisation): adds that
  organisation's approval; the approval that reaches the majority (``m // 2 + 1`` of the
  ``m`` organisations owning nodes at that moment) applies the change in the same
  transaction, checked again against the state of that moment;
- ``GetProposal(proposal id)``, ``GetProposals(["open"])``.

Calling the function directly is the deployment's first setting only (no registry or no
configuration yet: what ``uwbledger ledger init`` and the Fabric set-up do); afterwards it
is refused with a message naming ``Propose``. docs/ledger.md states the policy.
"""

from __future__ import annotations

import json
import re
from typing import Any, Iterator, Mapping, Sequence

from uwbledger.ledger.api import PATH_TRACKING, ChaincodeStub, ContractError, Creator, HistoryEntry
from uwbledger.ledger.contracts._common import (
    ROLE_ADMIN,
    ContractBase,
    canonical_json,
    check_args,
    parse_json,
    require_role,
)

PROPOSAL_PREFIX = "proposal/"
_ID_RE = re.compile(r"[A-Za-z0-9._-]{1,128}")
MAX_LISTED = 10000


def proposal_key(proposal_id: str) -> str:
    return PROPOSAL_PREFIX + proposal_id


def majority(orgs: int) -> int:
    """Approvals a change needs among ``orgs`` node-owning organisations."""
    return orgs // 2 + 1


class _DryRun:
    """A stub whose writes are dropped: runs a governed function to check a proposal."""

    def __init__(self, stub: ChaincodeStub) -> None:
        self._stub = stub

    def get_state(self, key: str) -> bytes | None:
        return self._stub.get_state(key)

    def put_state(self, key: str, value: bytes) -> None:
        pass

    def get_state_by_range(self, start_key: str, end_key: str) -> Iterator[tuple[str, bytes]]:
        return self._stub.get_state_by_range(start_key, end_key)

    def get_history_for_key(self, key: str) -> Sequence[HistoryEntry]:
        return self._stub.get_history_for_key(key)

    def get_creator(self) -> Creator:
        return self._stub.get_creator()

    def get_tx_id(self) -> str:
        return self._stub.get_tx_id()

    def get_tx_timestamp(self) -> tuple[int, int]:
        return self._stub.get_tx_timestamp()

    def get_channel_id(self) -> str:
        return self._stub.get_channel_id()

    def invoke_chaincode(self, chaincode_name: str, args: Sequence[bytes]) -> bytes:
        return self._stub.invoke_chaincode(chaincode_name, args)


class GovernedContract(ContractBase):
    """A contract with team-wide functions ``_apply_<name>(stub, fn, argument)`` (see module doc).

    Subclasses list them in :attr:`GOVERNED` and provide :meth:`is_set`.
    """

    #: team-wide functions: ``<name>`` called directly is the deployment's first setting only
    #: (:meth:`_direct`), the change itself is ``_apply_<name>``
    GOVERNED: tuple[str, ...] = ()

    def invoke(self, stub: ChaincodeStub, function: str, args: Sequence[bytes]) -> bytes:
        if function in self.GOVERNED:
            return self._direct(stub, function, args)
        return super().invoke(stub, function, args)

    def owners(self, stub: ChaincodeStub) -> Mapping[int, str]:
        """The node registry ``{node id: owner MSP id}`` (from ``pathtracking:GetNodes``)."""
        raw = stub.invoke_chaincode(PATH_TRACKING, [b"GetNodes"])
        return {int(k): v for k, v in json.loads(raw)["nodes"].items()}

    def is_set(self, stub: ChaincodeStub, function: str) -> bool:
        """False while the deployment may still call ``function`` directly."""
        raise NotImplementedError

    def _direct(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        """A governed function called directly: allowed only as the deployment's first setting."""
        check_args(fn, args, 1)
        require_role(stub, fn, (ROLE_ADMIN,))
        if self.is_set(stub, fn):
            orgs = sorted(set(self.owners(stub).values()))
            raise ContractError(
                f"{fn}: already set; a change needs Propose({fn!r}, argument) and Approve by the admins of a "
                f"majority of the node-owning organisations ({majority(len(orgs))} of {len(orgs)})")
        return getattr(self, f"_apply_{fn}")(stub, fn, args[0])

    def _voter(self, stub: ChaincodeStub, fn: str) -> tuple[str, list[str]]:
        msp = require_role(stub, fn, (ROLE_ADMIN,))
        orgs = sorted(set(self.owners(stub).values()))
        if msp not in orgs:
            raise ContractError(f"{fn}: {msp} owns no node and has no vote (voters: {orgs})")
        return msp, orgs

    def _fn_Propose(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 2)
        function = bytes(args[0]).decode("utf-8", "replace")
        if function not in self.GOVERNED:
            raise ContractError(f"{fn}: {function!r} is not a team-wide function of {self.name} "
                                f"(governed: {list(self.GOVERNED)})")
        msp, orgs = self._voter(stub, fn)
        argument = parse_json(fn, "argument", args[1])
        getattr(self, f"_apply_{function}")(_DryRun(stub), function, canonical_json(argument))  # checks it now
        proposal = {"id": stub.get_tx_id(), "function": function, "argument": argument, "proposer": msp,
                    "approvals": [msp], "status": "open"}
        return self._settle(stub, proposal, orgs)

    def _fn_Approve(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 1)
        msp, orgs = self._voter(stub, fn)
        proposal = self._proposal(stub, fn, args[0])
        if proposal["status"] != "open":
            raise ContractError(f"{fn}: proposal {proposal['id']} is {proposal['status']}")
        if msp in proposal["approvals"]:
            raise ContractError(f"{fn}: {msp} has approved proposal {proposal['id']} already")
        proposal["approvals"] = sorted(proposal["approvals"] + [msp])
        return self._settle(stub, proposal, orgs)

    def _settle(self, stub: ChaincodeStub, proposal: dict[str, Any], orgs: list[str]) -> bytes:
        """Store the proposal; apply it if its approvals by current voters reach the majority."""
        votes = [m for m in proposal["approvals"] if m in orgs]
        proposal["need"] = majority(len(orgs))
        if len(votes) >= proposal["need"]:
            function = proposal["function"]
            getattr(self, f"_apply_{function}")(stub, function, canonical_json(proposal["argument"]))
            proposal["status"] = "applied"
            proposal["applied_by"] = stub.get_tx_id()
        value = canonical_json(proposal)
        stub.put_state(proposal_key(proposal["id"]), value)
        return value

    def _proposal(self, stub: ChaincodeStub, fn: str, raw: bytes) -> dict[str, Any]:
        pid = bytes(raw).decode("utf-8", "replace")
        if not _ID_RE.fullmatch(pid):
            raise ContractError(f"{fn}: proposal id {pid[:40]!r} is malformed")
        value = stub.get_state(proposal_key(pid))
        if value is None:
            raise ContractError(f"{fn}: no proposal {pid}")
        return json.loads(value)

    def _fn_GetProposal(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        check_args(fn, args, 1)
        return canonical_json(self._proposal(stub, fn, args[0]))

    def _fn_GetProposals(self, stub: ChaincodeStub, fn: str, args: Sequence[bytes]) -> bytes:
        """``{"proposals": [...]}``: every proposal of this contract, by id; ``open`` (optional
        argument) lists only those still open."""
        check_args(fn, args, (0, 1))
        only_open = bool(args) and bytes(args[0]) == b"open"
        found = [json.loads(v) for _, v in stub.get_state_by_range(PROPOSAL_PREFIX, PROPOSAL_PREFIX[:-1] + "0")]
        if len(found) > MAX_LISTED:
            raise ContractError(f"{fn}: more than {MAX_LISTED} proposals; ask for one by id")
        return canonical_json({"proposals": [p for p in found if not only_open or p["status"] == "open"]})
