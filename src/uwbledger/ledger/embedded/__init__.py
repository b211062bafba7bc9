"""Embedded permissioned ledger: org CAs, signed and endorsed transactions, hash-chained blocks in SQLite.

See :mod:`uwbledger.ledger.embedded.ledger` for the transaction flow and
:mod:`uwbledger.ledger.embedded.blocks` for the formats.
"""

from uwbledger.ledger.embedded.ledger import (
    EmbeddedGateway,
    EmbeddedLedger,
    LedgerError,
    create_ledger,
    open_embedded_ledger,
)

__all__ = ["EmbeddedGateway", "EmbeddedLedger", "LedgerError", "create_ledger", "open_embedded_ledger"]
