"""Driver of a real pneumatic-muscle rig: serial protocol, device backends, driver node, board emulator."""
