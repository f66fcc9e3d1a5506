"""State estimation (paper sec. 3): the EKF linear algebra (eqs. 10-15), the observer on the
reduced model and the asynchronous multirate estimator core fed by message streams."""
