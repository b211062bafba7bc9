"""uwbledger.ledger"""
