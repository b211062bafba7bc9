"""A real Hyperledger Fabric v2.5 network of native processes on 127.0.0.1.

Topology (one channel, ``uwbchannel``):

* one orderer (etcdraft, single consenter), joined with the channel
  participation API (``osnadmin channel join``; no system channel), TLS on;
* six organisations ``Org1..Org6`` (MSP ids ``Org1MSP..Org6MSP``), one peer
  each (``peer1..peer6``), every peer its organisation's anchor peer, NodeOUs
  enabled (admin / client / peer / orderer OUs), TLS on;
* the chaincodes ``pathtracking`` and ``roleallocation`` as chaincode as a
  service: the peers have ``vm.endpoint`` blank and only the ``ccaas``
  external builder; each chaincode is one Python server process
  (``python -m uwbledger.ledger.fabric.chaincode_server``) that the peers dial;
  endorsement policy ``/Channel/Application/Endorsement`` = ``MAJORITY
  Endorsement`` (4 of 6 organisations).

Crypto material comes from one ``fabric-ca-server`` per organisation
(``ca-org1`` .. ``ca-org6``, ``ca-orderer``) when fabric-ca was built by
``uwbledger fabric install``, otherwise from ``cryptogen`` (same directory
layout; ``network.json`` says which). All configuration is generated here from Fabric's sampleconfig
files (installed by :mod:`uwbledger.ledger.fabric.install`), overriding paths,
ports, TLS, NodeOUs and builders.

State directory layout (default ``~/.local/state/uwbledger/fabric-network``,
``$UWBLEDGER_FABRIC_DIR`` or ``--dir``)::

    network.json     everything a client needs (read it with load_network)
    processes.json   how to (re)start each process
    run/NAME.pid     pid of each running process
    logs/NAME.log    each process's log; logs/admin.log: every CLI call made
    crypto/ config/ channel/ chaincode/ orderer/ peers/

Process names: ``orderer``, ``peer1`` .. ``peer6``, ``pathtracking``,
``roleallocation`` (the chaincode servers), ``ca-org1`` .. ``ca-org6``,
``ca-orderer`` (with fabric-ca).

This module is the network's public surface; the work is done by one module per
responsibility: :mod:`.layout` (names, paths), :mod:`.ports`, :mod:`.processes`
(typed process specs, supervision), :mod:`.enrollment` (CAs, cryptogen),
:mod:`.config` (configtx / orderer / core YAML), :mod:`.chaincode` (TLS of the
chaincode link, ccaas packages), :mod:`.admin` (the CLI tools),
:mod:`.lifecycle` (up, restart, down), :mod:`.status` and :mod:`.info`
(``network.json``).
"""

from __future__ import annotations


from .info import ChaincodeInfo, Identity, NetworkInfo, OrdererInfo, OrgInfo, PeerInfo, load_network
from .layout import (CHAINCODE_SEQUENCE, CHAINCODE_SERVER_MODULE, CHAINCODE_VERSION, CHAINCODES, CHANNEL,
                     DEFAULT_BATCH_TIMEOUT, DEFAULT_DIR_DISPLAY, DEFAULT_MAX_MESSAGE_COUNT, DEFAULT_PORT_BASE, DOMAIN,
                     ENDORSEMENT_POLICY, ENDORSEMENT_POLICY_REF, N_ORGS, FabricInputError, FabricNetworkError,
                     state_dir)
from .lifecycle import down, up
from .ports import Ports, ephemeral_port_range, free_port_base
from .processes import ProcessSpec, start_process, stop_process
from .status import channel_height, format_status, peer_cli, query_committed, status

__all__ = [
    "CHAINCODES", "CHAINCODE_SEQUENCE", "CHAINCODE_SERVER_MODULE", "CHAINCODE_VERSION", "CHANNEL",
    "DEFAULT_BATCH_TIMEOUT", "DEFAULT_DIR_DISPLAY", "DEFAULT_MAX_MESSAGE_COUNT", "DEFAULT_PORT_BASE", "DOMAIN",
    "ENDORSEMENT_POLICY", "ENDORSEMENT_POLICY_REF", "N_ORGS",
    "ChaincodeInfo", "FabricInputError", "FabricNetworkError", "Identity", "NetworkInfo", "OrdererInfo", "OrgInfo", "PeerInfo", "Ports",
    "ProcessSpec", "channel_height", "down", "ephemeral_port_range", "format_status", "free_port_base",
    "load_network", "peer_cli", "query_committed", "start_process", "state_dir", "status", "stop_process", "up",
]
