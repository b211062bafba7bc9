"""uwbledger.pipeline"""
