# The plant as before issue #17: every stream sampled at 500 Hz at the same instants, one stamp
# per sample for the three topics (the paper's measurement rate, sec. 4.2).
name: aligned
description: every stream at 500 Hz, one stamp per sample (the plant before #17)
seed: 0
joints:     {rate_hz: 500.0}
curvatures: {rate_hz: 500.0}
torques:    {rate_hz: 500.0}
