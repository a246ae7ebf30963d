"""The ROS 2 side of the interface contract, shared by every pm-ilc node.

:mod:`pm_description.interface` says *what* crosses the graph (names, types,
units, QoS as plain data); this package turns it into rclpy objects and runs
nodes the Jazzy way:

- :mod:`.qos`: QoS profiles, message and service classes of the contract;
- :mod:`.parameters`: scenario parameters declared with descriptors;
- :mod:`.node_runner`: the executor choice and the ``main`` every node uses;
- :mod:`.serialization`: exact CDR bytes of a message, message classes by name;
- :mod:`.reference_codec`: the periodic reference <-> ``JointTrajectory``;
- pure helpers (no rclpy): :mod:`.cdr` (CDR templates and readers of the loop's
  messages), :mod:`.stamps` (Time <-> integer nanoseconds) and :mod:`.realtime`
  (opt-in SCHED_FIFO).
"""
