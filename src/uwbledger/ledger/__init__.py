"""uwbledger.ledger: the two smart contracts and the ledger backends.

:func:`open_ledger` returns a session for either backend:

- ``"embedded"``: :mod:`uwbledger.ledger.embedded` (this package, SQLite);
- ``"fabric"``: a real Hyperledger Fabric network via
  ``uwbledger.ledger.fabric.backend.open_fabric_ledger`` (imported lazily; fails
  loudly if Fabric is not available).

A session (:class:`uwbledger.ledger.api.LedgerSession`) has ``.gateway(label) ->
Gateway`` (labels ``Org1/client``, ``Org1/admin``...), ``.identities`` (the
labels), ``.backend`` and ``.close()``; what a backend can do beyond that it
declares in :data:`uwbledger.ledger.api.BACKEND_CAPABILITIES`.
:func:`open_client` opens a ledger and wraps it in the
:class:`~uwbledger.ledger.client.LedgerClient`, the one port the pipeline uses.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from uwbledger.ledger.api import LedgerSession
    from uwbledger.ledger.client import LedgerClient


def open_ledger(backend: str, path: str | os.PathLike[str], scenario: Any = None, *, create: bool = True,
                **options: Any) -> "LedgerSession":
    """Open (and by default create) a ledger for ``scenario`` at ``path``.

    ``scenario`` is a :class:`uwbledger.scenario.Scenario` (default: the paper's
    layout when the ledger has to be created). Extra ``options`` go to the
    backend (embedded: ``policy``, ``max_batch``, ``verify_signatures_at_commit``).
    """
    if backend == "embedded":
        from uwbledger.ledger.embedded import open_embedded_ledger

        return open_embedded_ledger(path, scenario, create=create, **options)
    if backend == "fabric":
        try:
            from uwbledger.ledger.fabric.backend import open_fabric_ledger
        except ImportError as exc:
            raise RuntimeError(f"ledger backend 'fabric' is not available: {exc}") from exc
        return open_fabric_ledger(path, scenario, **options)
    raise ValueError(f"unknown ledger backend {backend!r} (expected 'embedded' or 'fabric')")


def open_client(backend: str, path: str | os.PathLike[str], scenario: Any) -> "LedgerClient":
    """Open (creating) the ledger of ``backend`` at ``path`` for ``scenario`` behind a
    :class:`~uwbledger.ledger.client.LedgerClient`; ``client.close()`` closes the ledger."""
    from uwbledger.ledger.client import LedgerClient

    session = open_ledger(backend, path, scenario, create=True)
    try:
        return LedgerClient(session, scenario)
    except BaseException:
        session.close()
        raise


__all__ = ["open_client", "open_ledger"]
