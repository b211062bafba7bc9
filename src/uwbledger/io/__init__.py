"""uwbledger.io"""
