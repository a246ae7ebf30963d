"""Offline tools of pm-ilc: the paper's reproduction, comparisons, sweeps, bag analysis and figures."""
