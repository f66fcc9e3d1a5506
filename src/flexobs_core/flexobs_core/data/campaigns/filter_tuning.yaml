# Example campaign (docs/campaigns.md): the observer's model-error density q_model against
# the torque input (measured by the torque sensors, or the applied torques known exactly),
# with a 1.5 x payload mismatch.  4 x 2 points x 3 seeds = 24 short runs.
name: filter_tuning
seeds: [0, 1, 2]
fixed:
  payload_factor: 1.5
  duration: 1.5
  settle: 0.3
grid:
  q_model: [1.0e-8, 1.0e-6, 1.0e-4, 1.0e-2]
  torque_input: [measured, applied]
