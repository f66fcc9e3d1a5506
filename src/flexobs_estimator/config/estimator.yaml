# flexobs estimator node parameters (estimator_node --ros-args --params-file estimator.yaml).
# Every parameter is read-only (set at start) and validated: a bad value stops the node
# with an error naming it. Filter parameters are those of flexobs_core.estimation.EstimatorConfig
# (same names); Q, R and P0 as in flexobs_core.observer. `/**` applies to any node name.
/**:
  ros__parameters:
    # observer: 'reduced' (modified Craig-Bampton, the paper's) or 'full' (full-order baseline,
    # slow) [reduced | full]
    filter: "reduced"
    # mechanism YAML of the nominal model; empty = packaged six-bar
    mechanism: ""
    # nominal measurement period [s] [range 0.0001 .. 1]
    sample_dt: 0.002
    # RK4 substeps per measurement period [range 1 .. 1000]
    n_substeps: 20
    # prediction: 'rk4' (paper), 'll' (local linearisation), 'auto' (rk4 if stable) [rk4 | ll |
    # auto]
    predictor: "auto"
    # EKF interval: 'numba' (compiled kernels), 'python' (numpy reference), 'auto' (numba when
    # the model allows) [numba | python | auto]
    backend: "auto"
    # Q: model-error spectral density on the elastic accelerations [range 1e-20 .. 1e+06]
    q_model: 1.0e-06
    # Q: same on the ERLS accelerations [(rad/s^2)^2 s] [range 1e-20 .. 1e+06]
    q_model_rigid: 1.0e-06
    # R = diag((scale x Table-3 sigma)^2) [range 1e-06 .. 1e+06]
    sigma_scale_R: 1.0
    # initial std of q [rad] [range 1e-12 .. 10]
    p0_q: 0.01
    # initial std of the elastic coordinates [range 1e-12 .. 10]
    p0_u: 0.0001
    # initial std of the rates [range 1e-12 .. 100]
    p0_rate: 0.01
    # NIS (chi-square) gate on updates; 0 = off [range 0 .. 1e+09]
    gate: 0.0
    # a longer gap between samples [s] re-initialises the filter [range 0.0001 .. 3600]
    max_gap: 0.1
    # low-pass of the measured torques [Hz]; 0 = off (paper) [range 0 .. 10000]
    torque_filter_hz: 0.0
    # torques fed to the filter: 'measured' (/flexobs/measured_torques, the paper) or 'applied'
    # (/flexobs/applied_torques: the torque the plant applied, i.e. the command, in a closed loop)
    # [measured | applied]
    torque_input: "measured"
    # torque_input 'applied': Q uses this x Table-3 sigma_T as the input's noise (the drive's
    # error on the command) [range 0 .. 10]
    applied_torque_sigma_scale: 0.05
    # incomplete samples kept waiting for their parts [range 1 .. 1000]
    max_pending: 250
    # re-initialise after a divergence
    reset_on_divergence: true
    # consecutive late parts taken as time going back (reset) [range 1 .. 100000]
    time_jump_parts: 30
    # accepted updates in the convergence NIS window [range 1 .. 100000]
    converged_window: 250
    # converged: window mean NIS < factor x dim(y) [range 0.001 .. 1e+06]
    converged_nis_factor: 2.0
    # fixed (ground) frame of /flexobs/state tip_* and /flexobs/tip_pose
    frame_id: "world"
    # keep-last depth of the best-effort measurement subscriptions (absorbs bursts of a late
    # plant) [range 1 .. 1000]
    sensor_qos_depth: 500
    # period of /diagnostics [s] [range 0.05 .. 60]
    diagnostics_period: 1.0
    # fill FlexState.covariance (state_dim^2 values)
    publish_covariance: true
    # after publishing a sample, predict to the next nominal stamp (the next sample then only
    # needs the correction: lower latency, same numbers)
    predict_ahead: true
    # SCHED_FIFO priority of the node's threads (1-98; 0 = normal scheduler): wakeups preempt
    # other work at once (flexobs_ros.realtime) [range 0 .. 98]
    realtime_priority: 0
