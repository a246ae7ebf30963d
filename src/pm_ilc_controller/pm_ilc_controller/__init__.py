"""Robust BLF-ILC controller of a pneumatic muscle: pure law, buffers, offline run, ROS 2 node."""
