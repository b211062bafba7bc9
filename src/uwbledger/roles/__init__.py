"""uwbledger.roles"""
