"""flexobs estimator: the reduced-order EKF on ROS 2 topics, markers, bag tools."""
