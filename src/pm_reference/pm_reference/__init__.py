"""ROS 2 node that publishes the periodic reference trajectory of a scenario."""
