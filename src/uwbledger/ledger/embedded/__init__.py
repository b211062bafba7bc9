"""Embedded permissioned ledger (see ledger.py)."""
