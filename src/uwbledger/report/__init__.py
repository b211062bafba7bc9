"""uwbledger.report"""
