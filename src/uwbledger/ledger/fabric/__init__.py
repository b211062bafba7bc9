"""uwbledger.ledger.fabric: the real Hyperledger Fabric v2.5 backend.

- :mod:`.install`, :mod:`.source` -- ``uwbledger fabric install``: Fabric (and fabric-ca) built from
  a verified source, cached outside the checkout.
- :mod:`.network` -- ``uwbledger fabric up | down | status``: six organisations, one etcdraft orderer,
  channel ``uwbchannel``, chaincode as a service; ``load_network(dir)`` reads ``network.json``. Its
  parts: :mod:`.layout`, :mod:`.ports`, :mod:`.processes`, :mod:`.enrollment`, :mod:`.config`,
  :mod:`.chaincode`, :mod:`.admin`, :mod:`.lifecycle`, :mod:`.status`, :mod:`.info`.
- :mod:`.chaincode_server`, :mod:`.shim` -- the Python chaincode-as-a-service server the peers dial.
- :mod:`.gateway`, :mod:`.backend` -- the Python Fabric Gateway client.

Nothing is imported here, so ``import uwbledger.ledger.fabric`` needs no optional dependency.
See docs/fabric.md.
"""
