"""Core of pm-ilc: plant models, trajectories, scenario schema, interface contract, rig URDF."""
