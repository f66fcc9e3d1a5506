# flexobs plant node parameters (plant_node --ros-args --params-file plant.yaml).
# Every parameter is read-only (set at start) and validated: a bad value stops the node
# with an error naming it. `/**` applies to the node under any name.
/**:
  ros__parameters:
    # mechanism YAML file; empty = the packaged six-bar (paper sec. 4.1)
    mechanism: ""
    # payload mass x this factor in the plant (model mismatch) [-] [range 0 .. 100]
    payload_factor: 1.0
    # add Table-3 Gaussian noise to every sensor
    noise: true
    # seed of the sensor noise (same seed = same noise sequence) [range 0 .. 2.14748e+09]
    seed: 0
    # ADC resolution [bit] [range 4 .. 32]
    adc_bits: 24
    # ADC input range +-[V] [range 0.001 .. 1000]
    adc_range: 10.0
    # sample (publication) rate [Hz]; 1/rate must be a multiple of integration_step [range 1 ..
    # 2000]
    publish_rate: 500.0
    # internal step of the truth integrator [s] [range 1e-06 .. 0.01]
    integration_step: 0.0001
    # 'reference': rigid computed torques of the mechanism file's reference motion (six-bar: the
    # semicircle); 'external': torques from /flexobs/torque_commands [reference | external]
    input_mode: "reference"
    # duration of a semicircle motion [s]; 0 = the mechanism file's (six-bar: 3 s) [range 0 ..
    # 3600]
    motion_duration: 0.0
    # radius of a semicircle motion of the tip [m]; 0 = the mechanism file's (six-bar: 0.15 m)
    # [range 0 .. 1]
    motion_radius: 0.0
    # after the motion: 'hold' (zero torque, rings down) or 'repeat' (back and forth) [hold |
    # repeat]
    end_mode: "hold"
    # stop publishing and exit after this simulated time [s]; 0 = run until shut down [range 0 ..
    # 1e+06]
    duration: 0.0
    # fixed (ground) frame of the truth tip pose and FlexState
    frame_id: "world"
    # publish /flexobs/truth and /flexobs/truth/tip_pose
    publish_truth: true
    # before starting the clock, wait until this many subscriptions match each measurement topic
    # (torques: measured + applied) and, with input_mode external, a publisher matches
    # /flexobs/torque_commands (the controller creates it once ready) (0 = start at once)
    # [range 0 .. 100]
    wait_for_subscribers: 0
    # give up waiting for subscribers after this [s] and start [range 0 .. 3600]
    wait_timeout: 60.0
    # input_mode=reference: samples the simulation may run ahead of publication (absorbs
    # integrator jitter; external mode is strictly causal) [range 1 .. 10000]
    lead: 500
    # 'wallclock': sample k published at start + k / rate; 'lockstep' (input_mode external):
    # wait for the command answering each sample (stamp-labelled), not wall-clock paced
    # [wallclock | lockstep]
    pacing: "wallclock"
    # pacing=lockstep: wait at most this for the command answering a sample, then hold the
    # last one (a miss) [s] [range 0.001 .. 3600]
    lockstep_timeout: 1.0
    # when the simulation fails (the mechanism leaves its model: loop closure, divergence):
    # 'hold' = log it, /diagnostics ERROR, keep publishing the last good state; 'exit' = log it
    # and exit with code 2 [hold | exit]. Torques are clipped to the mechanism's torque_limit
    # per actuator first (SCHEMA.md), so only a mechanism driven out of its model fails.
    on_failure: "hold"
    # sensor profile: a shipped name (aligned, drivers, jitter, dropouts, slow_strain) or a YAML
    # file (docs/sensor_profiles.md): each stream at its own rate, offset, jitter, dropouts and
    # stamps, the truth at every instant of any stream. 'aligned' at publish_rate = one stamp per
    # sample for every topic (as before #17); any other needs input_mode 'reference'
    sensor_profile: "aligned"
    # SCHED_FIFO priority of the node's threads (1-98; 0 = normal scheduler): samples leave on
    # time on a busy machine; its simulation worker runs one above (SCHED_FIFO) with input_mode
    # external (on the loop's critical path), normally in reference mode [range 0 .. 98]
    realtime_priority: 0
