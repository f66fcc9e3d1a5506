"""flexobs plant node: the simulated flexible mechanism on ROS 2 topics."""
