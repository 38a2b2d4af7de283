"""The command-line edge shared by the three programs: help formatter, error printing, the report view.
"""
