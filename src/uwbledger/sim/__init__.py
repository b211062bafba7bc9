"""uwbledger.sim"""
