"""Offline tools of pm-ilc.

The paper's reproduction, comparisons, sweeps, bag analysis and figures.
"""
