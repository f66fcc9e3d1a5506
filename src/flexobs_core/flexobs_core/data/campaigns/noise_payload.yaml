# Example campaign (docs/campaigns.md): how the six-bar's estimate degrades with a heavier
# plant payload (eq. 21, Fig. 11) and noisier sensors, the observer keeping its nominal model
# and noise.  3 x 3 points x 4 seeds = 36 short runs (~1 min on 2 cores):
#   ./flexobs campaign src/flexobs_core/flexobs_core/data/campaigns/noise_payload.yaml
name: noise_payload
description: payload mismatch x sensor noise level, six-bar, reduced EKF
seeds: {start: 0, count: 4}        # run j of every point uses noise seed j
fixed:
  duration: 1.5                    # a shortened semicircle [s]
  settle: 0.3
grid:
  payload_factor: [1.0, 1.5, 2.0]  # plant payload / nominal
  noise_scale: [0.5, 1.0, 2.0]     # every sensor's noise std x this (R stays nominal)
