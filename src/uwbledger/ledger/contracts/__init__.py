"""The smart contracts, written only against :class:`uwbledger.ledger.api.ChaincodeStub`.

- :class:`PathTrackingContract` (chaincode ``pathtracking``): node ownership and positions.
- :class:`RoleAllocationContract` (chaincode ``roleallocation``): configuration and roles.
- :class:`TrustContract` (chaincode ``trust``): range evidence, the consistency check, suspects.

They do no I/O and read no clock, so they run unchanged on the embedded ledger
and inside a Fabric chaincode-as-a-service shim.
"""

from __future__ import annotations

from uwbledger.ledger.api import SmartContract
from uwbledger.ledger.contracts._common import canonical_json, cert_role_and_name
from uwbledger.ledger.contracts.pathtracking import PathTrackingContract
from uwbledger.ledger.contracts.roleallocation import RoleAllocationContract
from uwbledger.ledger.contracts.trust import TrustContract


def all_contracts() -> dict[str, SmartContract]:
    """Fresh instances of every contract, keyed by chaincode name."""
    contracts: list[SmartContract] = [PathTrackingContract(), RoleAllocationContract(), TrustContract()]
    return {c.name: c for c in contracts}


__all__ = ["PathTrackingContract", "RoleAllocationContract", "TrustContract", "all_contracts", "canonical_json",
           "cert_role_and_name"]
