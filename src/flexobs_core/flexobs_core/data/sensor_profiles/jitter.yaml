# drivers + a random delay of 0.1-0.5 ms on every sample of every stream (offset 0.1 ms + a
# uniform delay U[0, 0.4 ms), drawn per sample with the profile's seed).
name: jitter
description: drivers + random per-sample delays of 0.1-0.5 ms on every stream
seed: 0
joints:     {rate_hz: 1000.0, offset_s: 0.0001, jitter_s: 0.0004}
curvatures: {rate_hz: 500.0, offset_s: 0.0004, jitter_s: 0.0004}
torques:    {rate_hz: 1000.0, offset_s: 0.0001, jitter_s: 0.0004}
