"""Bring-up of a pm-ilc trial from one command (processes, no launch), and pm_ilc_ctl."""
