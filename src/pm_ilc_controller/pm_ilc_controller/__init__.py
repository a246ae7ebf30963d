"""Robust BLF-ILC controller of a pneumatic muscle: the pure law core and the controller node."""
