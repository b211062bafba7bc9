"""uwbledger.localization"""
