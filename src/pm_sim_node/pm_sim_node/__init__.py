"""ROS 2 node that simulates the pneumatic-muscle plant of pm_description."""
