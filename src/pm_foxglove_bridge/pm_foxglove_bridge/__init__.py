"""A live view of a trial in Foxglove: the bridge node and the layout that plots its channels.

The pure part (no rclpy): :mod:`pm_foxglove_bridge.channels` (which contract topic
becomes which Foxglove channel, with which ros2msg schema and decimation; the
derived JSON channels) and :mod:`pm_foxglove_bridge.layout` (the layout file,
``docs/foxglove/pm_ilc.json``).  The ROS shell: :mod:`pm_foxglove_bridge.bridge_node`.
"""
