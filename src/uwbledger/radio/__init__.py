"""uwbledger.radio"""
