# flexobs controller node parameters (controller_node --ros-args --params-file controller.yaml).
# Every parameter is read-only (set at start) and validated: a bad value stops the node
# with an error naming it. Gains and filters are those of flexobs_core.control.tracking.ControllerGains
# (same names). `/**` applies to the node under any name.
/**:
  ros__parameters:
    # mechanism YAML of the controller's model; empty = packaged six-bar
    mechanism: ""
    # duration of the semicircle to track [s] (the plant's reference motion_duration in open loop)
    # [range 0.1 .. 3600]
    motion_duration: 1.0
    # radius of the semicircle of the tip [m] [range 0.001 .. 1]
    motion_radius: 0.15
    # --- target 'planned' (the default; flexobs_core.control.targets.PlannedMotion) ---
    # bandwidth of the PD on the deviation of the estimate from the planned estimate, gains from
    # the model: K = W M_qq W, D = 2 zeta W M_qq (W = 2 pi bandwidth diag(pd_scale)) [Hz]; 0 = off
    pd_bandwidth_hz: 1.0
    # per-joint factor on pd_bandwidth_hz [-]
    pd_scale: [1.0, 1.0, 1.0]
    # target 'planned': per-joint factor on the PD bandwidth during the motion, ramped to 1 over
    # pd_motion_ramp after it (q3: 0, its estimate is off by 4-7 mrad in the fast motion, the
    # feedforward alone tracks it) [-]
    pd_motion_scale: [2.0, 2.0, 0.0]
    # target 'planned': raised-cosine ramp of the PD from pd_motion_scale to 1 after the motion [s]
    # [range 0 .. 60]
    pd_motion_ramp: 0.1
    # damping ratio of the PD [range 0 .. 10]
    pd_damping_ratio: 0.7
    # learning iterations of the feedforward on the controller's model (0 = the rigid computed
    # torques) [range 0 .. 20]
    plan_iterations: 2
    # zero-phase low-pass of the learning correction (below the first elastic mode) [Hz]
    plan_cutoff_hz: 5.0
    # high-pass of the damped mode's deviation from its planned bending (damp the vibration band
    # only) [Hz]; 0 = off
    modal_highpass_hz: 3.0
    # --- targets 'rigid' / 'nominal' (kept for comparison) ---
    # joint stiffness per ERLS coordinate [N m/rad]
    kp: [20.0, 20.0, 0.5]
    # joint damping per ERLS coordinate [N m s/rad]
    kd: [2.0, 2.0, 0.05]
    # damping of the tip elastic velocity, x and y [N s/m]
    d_el: [0.0, 0.0]
    # sign of the elastic damping torque J^T D v (+1: push the hubs with the tip's elastic
    # velocity, see flexobs_core.control.tracking) [1.0 | -1.0]
    damping_sign: 1.0
    # tip-deflection compensation gain (0 = off, 1 = full) [range 0 .. 1.5]
    k_comp: 0.0
    # low-pass of the estimated tip deflection for the compensation [Hz]; 0 = off [range 0 ..
    # 10000]
    comp_cutoff_hz: 5.0
    # low-pass of the estimated joint rates in the D term [Hz]; 0 = off [range 0 .. 10000]
    qd_cutoff_hz: 0.0
    # low-pass of the estimated tip elastic velocity in the damping term [Hz]; 0 = off [range 0 ..
    # 10000]
    vel_cutoff_hz: 30.0
    # high-pass of the estimated tip elastic velocity in the damping term (only the vibration, not
    # the slow bending) [Hz]; 0 = off [range 0 .. 10000]
    vel_highpass_hz: 5.0
    # per joint: two first-order low-passes on its D torque (keeps the loop latency from pumping
    # the 40-160 Hz modes through the hubs) [Hz]; 0 = off (q3: its light link needs the phase)
    d_cutoff_hz: [0.0, 0.0, 0.0]
    # active damping of the estimated first elastic mode: modal force -g eta_dot [1/s] (adds a
    # damping ratio g / 2 omega); 0 = off [range 0 .. 10000]
    modal_gain: 15.0
    # per actuator: share of the modal damping (x its rigid inertia; 0 = that motor does none) [-]
    modal_weights: [1.0, 1.0, 0.0]
    # elastic mode damped by modal_gain (1 = the lowest) [range 1 .. 100]
    modal_mode: 1
    # PD on the rigid-mode coordinates of the estimated reduced state (M_qq^-1 M_q. p: no elastic
    # mode in them, so the PD cannot pump one over the loop latency) instead of the ERLS q
    rigid_filter: true
    # period at which the plant latches commands [s] (the estimator's sample_dt) [range 0.0001 ..
    # 1]
    sample_period: 0.002
    # evaluate the law for the sample at which the command will act (next sample boundary after
    # now + command_transit, at most max_latency_samples): trajectory time advanced, estimate
    # extrapolated, modal oscillation phase-advanced
    latency_compensation: true
    # expected time from publishing a command to the plant having it [s] [range 0 .. 1]
    command_transit: 0.0005
    # the estimator's parameter file: the controller builds the same observer (nominal estimate,
    # modal damping); empty = the estimator's defaults
    estimator_params_file: ""
    # saturation per actuator [N m]
    tau_max: [5.0, 5.0, 0.5]
    # add the feedforward torques: target 'planned' the learned ones of the plan, else the rigid
    # computed torques of the semicircle
    feedforward: true
    # 'planned' (learned feedforward on the model + PD on the deviation from the planned
    # estimate), 'rigid' (inverse kinematics of the path) or 'nominal' (the model's flexible
    # response to the rigid feedforward) [planned | rigid | nominal]
    target: "planned"
    # integration step of the nominal response [s] [range 1e-06 .. 0.01]
    nominal_h: 0.0001
    # nominal response simulated past the motion [s] [range 0 .. 60]
    nominal_settle: 1.0
    # zero-phase low-pass of the nominal target [Hz]; 0 = off [range 0 .. 1000]
    nominal_cutoff_hz: 5.0
    # feed the nominal target's tip-error correction forward (rigid torques of the joint shift)
    nominal_ff: true
    # add the estimator's own (noise-free) error along the plan to the target
    nominal_estimate: false
    # no usable estimate for this long [s] stops the commands (NaN); until then the plant holds
    # the last one [range 0.001 .. 60]
    stale_timeout: 0.05
    # period of the staleness check and of the NaN commands while stale [s] [range 0.001 .. 10]
    watchdog_period: 0.01
    # an estimate whose stamp is older than this on arrival (node clock) is not used (no command:
    # the plant holds the last one; stale_timeout without a usable one stops the commands): the
    # loop cannot be compensated for more [s]; 0 = off [range 0 .. 60]
    max_estimate_age: 0.02
    # compensate exactly this many samples of latency instead of the estimate's age on the clock
    # (1 with the plant's pacing=lockstep, whose stamps are not wall-clock); 0 = from the clock
    # [range 0 .. 1000]
    fixed_latency_samples: 0
    # latency compensation never assumes more than this many samples [range 1 .. 1000]
    max_latency_samples: 10
    # the motion starts this long after the first estimate's stamp [s] [range 0 .. 3600]
    start_delay: 0.0
    # SCHED_FIFO priority of the node's threads (1-98; 0 = normal scheduler): an estimate's
    # wakeup preempts other work at once (flexobs_ros.realtime) [range 0 .. 98]
    realtime_priority: 0
