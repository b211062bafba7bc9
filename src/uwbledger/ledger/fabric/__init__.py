"""uwbledger.ledger.fabric"""
