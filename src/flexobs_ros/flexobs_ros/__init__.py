"""ROS helpers shared by the flexobs nodes (plant, estimator, controller)."""
