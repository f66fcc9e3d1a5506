# A slow strain-gauge DAQ: encoders at 1 kHz, strain at 250 Hz 0.3 ms after the encoders'
# tick, torques at 1 kHz.
name: slow_strain
description: joints 1 kHz, strain 250 Hz +0.3 ms, torques 1 kHz
seed: 0
joints:     {rate_hz: 1000.0, offset_s: 0.0}
curvatures: {rate_hz: 250.0, offset_s: 0.0003}
torques:    {rate_hz: 1000.0, offset_s: 0.0}
