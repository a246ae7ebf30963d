"""Drive a real pneumatic-muscle rig: serial protocol, link, device backends, node, emulator."""
