"""Experiments users run on trained policies: the one-factor robustness table (robustness.py).

The command-line wrappers live in scripts/; the logic, and what tests import, lives here.
"""
