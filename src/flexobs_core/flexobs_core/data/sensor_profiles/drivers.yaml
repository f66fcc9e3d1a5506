# Separate drivers on one clock: encoders through ros2_control at 1 kHz, a strain-gauge DAQ at
# 500 Hz sampling 0.3 ms after the encoders' tick, torques from the motor currents at 1 kHz.
name: drivers
description: joints 1 kHz, strain 500 Hz +0.3 ms, torques 1 kHz (separate drivers, one clock)
seed: 0
joints:     {rate_hz: 1000.0, offset_s: 0.0}
curvatures: {rate_hz: 500.0, offset_s: 0.0003}
torques:    {rate_hz: 1000.0, offset_s: 0.0}
