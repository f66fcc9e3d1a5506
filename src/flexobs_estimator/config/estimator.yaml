# flexobs estimator node parameters (estimator_node --ros-args --params-file estimator.yaml).
# Every parameter is read-only (set at start) and validated: a bad value stops the node
# with an error naming it. Filter parameters are those of flexobs_core.estimation.estimator.EstimatorConfig
# (same names); Q, R and P0 as in flexobs_core.estimation.observer. `/**` applies to any node name.
/**:
  ros__parameters:
    # observer: 'reduced' (modified Craig-Bampton, the paper's) or 'full' (full-order baseline,
    # slow) [reduced | full]
    filter: "reduced"
    # mechanism YAML of the nominal model; empty = packaged six-bar
    mechanism: ""
    # nominal measurement period [s] [range 0.0001 .. 1]
    sample_dt: 0.002
    # RK4 substeps per measurement period (predictor 'auto': at least this many, more when the
    # reduced model's highest mode needs them) [range 1 .. 1000]
    n_substeps: 20
    # prediction: 'rk4' (paper), 'll' (local linearisation), 'auto' (reduced filter: rk4 with
    # enough substeps, reduction.rk4_plan; full filter: rk4 if stable, else ll) [rk4 | ll | auto]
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
    # NIS (chi-square, dof 6) gate on updates: a sample whose NIS exceeds it is not used (the
    # filter predicts through it); 0 = off. 1000: the six-bar's clean NIS peaks at 27 (1501
    # samples), so no clean sample is gated; a 10 1/m curvature glitch has NIS ~1e10
    # [range 0 .. 1e+09]
    gate: 1000.0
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
    # consecutive parts out of the accepted time range (older than the re-filtering window or too
    # far ahead), stamps not decreasing among themselves, taken as time having jumped (a bag
    # replayed, a clock stepped): reset [range 1 .. 100000]
    time_jump_parts: 30
    # accepted updates in the convergence NIS window [range 1 .. 100000]
    converged_window: 250
    # converged: window mean NIS < factor x dim(y) [range 0.001 .. 1e+06]
    converged_nis_factor: 2.0
    # angle plausibility gate [rad/s]: a sample whose angles moved more than this x dt +
    # angle_gate_sigma x sqrt(P_qq + R_qq) from the estimate is not used (predicted through,
    # counted rejected_implausible); 0 = off. 50: the semicircle moves < 3 rad/s [range 0 .. 1e+06]
    max_joint_rate: 50.0
    # k of the plausibility gate's k-sigma term (estimate covariance + sensor noise) [range 0 .. 1e+06]
    angle_gate_sigma: 10.0
    # torque bound [N m] of actuators without a mechanism torque_limit (with one: that limit + 6
    # Table-3 sigma_T); a torque beyond it is not taken, the last good torque stays held
    # (rejected_torque); 0 = no bound [range 0 .. 1e+09]
    max_torque: 20.0
    # consecutive rejected samples (either gate) after which the filter re-initialises from the
    # measurement (rejection_resets): the mechanism really is elsewhere [range 1 .. 100000]
    max_rejections: 10
    # [s] of stamp time a part waits for the parts of the same stamp from streams that usually
    # share its stamps; beyond it a part is fused late (lag_window) [range 0 .. 10]
    fusion_window: 0.01
    # a stream delivered more than fusion_window behind the newest stamp is waited for that long
    # (at most lag_window) while it stays behind: no re-filtering per sample under a sustained
    # skew (off: see docs/fusion.md)
    wait_for_late_streams: false
    # [s] a part older than the last fused event but within this of the newest stamp is fused in
    # order by re-filtering; older ones are late_parts; 0 = no re-filtering [range 0 .. 10]
    lag_window: 0.05
    # fused events kept for re-filtering (bounds memory and the CPU one late part can cost)
    # [range 1 .. 100000]
    max_history: 100
    # [s] a stream without a part for this long (stamp time) is silent: reported (diagnostics
    # WARN), not waited for [range 0.0001 .. 3600]
    sensor_timeout: 0.05
    # [s] torques older than this are stale: the last stays held, Q per torque_stale_sigma and
    # torque_stale_growth [range 0.0001 .. 3600]
    torque_timeout: 0.02
    # [N m] std of the unknown torque change while torques are stale, if above the channel's
    # sigma_T; 0 = its own sigma_T [range 0 .. 1e+06]
    torque_stale_sigma: 0.0
    # [1/s] while torques are stale their variance grows as a random walk from the held torque's
    # stamp: sigma^2 (1 + this x age), per channel (its sigma_T or torque_stale_sigma), through
    # the input matrix into Q; 0 = constant [range 0 .. 1e+06]
    torque_stale_growth: 100.0
    # [s] a part stamped more than this after the newest accepted stamp is rejected
    # (future_parts), not obeyed [range 0.001 .. 1e+09]
    future_tolerance: 10.0
    # 'name=sigma, ...': noise std of these channels (angle sensors, curvatures, actuators by the
    # mechanism's names) instead of the mechanism file's: your encoders', your strain DAQ's; empty
    # = the file's
    sensor_sigma: ""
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
    # publish per update (publish_rate 0) only the newest estimate of each batch of messages
    # taken at once (more than one only when the node is behind: the backlog's estimates are
    # computed, the older ones not published; counted, /diagnostics coalesced_outputs): bounded
    # latency when publishing is what it cannot keep up with
    coalesce_outputs: false
    # no ~/reset service: nobody can reset this estimator (e.g. a monitoring instance)
    read_only: false
    # SCHED_FIFO priority of the node's threads (1-98; 0 = normal scheduler): wakeups preempt
    # other work at once (flexobs_ros.realtime) [range 0 .. 98]
    realtime_priority: 0
    # [s] a measurement stamped farther than this from the node's clock (use_sim_time respected)
    # is rejected (clock_rejected_parts), not obeyed; 0 = off (a bag played without use_sim_time
    # carries its old stamps) [range 0 .. 1e+09]
    clock_tolerance: 0.0
    # [Hz] 0 = publish on every update (each message fused); > 0 = publish at this rate the
    # estimate predicted to the node clock's time (use_sim_time respected), robot_localization's
    # frequency + predict_to_current_time [range 0 .. 10000]
    publish_rate: 0.0
    # where angles and torques come from: 'flexobs' (the three flexobs topics), 'joint_states'
    # (ros2_control's joint_state_broadcaster topic: positions = angles, efforts = torques if
    # joint_states_effort; curvatures from /flexobs/curvatures), 'both'
    measurement_inputs: "flexobs"
    # the sensor_msgs/JointState topic of measurement_inputs 'joint_states'/'both' (all robot
    # joints; others than the mapped ones ignored)
    joint_states_topic: "/joint_states"
    # 'robot_joint=sensor, ...': which joint's position is each angle sensor of the mechanism;
    # empty = the same names
    joint_states_angles: ""
    # take the torques from the joint_states efforts (false: from the torque topic of
    # torque_input)
    joint_states_effort: true
    # 'robot_joint=actuator, ...': which joint's effort is each actuator's torque; empty = the
    # same names
    joint_states_efforts: ""

# Counters (flexobs_core.estimation.estimator.COUNTERS): the same names and values in every
# /flexobs/estimator_status (EstimatorStatus fields), /diagnostics (keys) and
# `./flexobs reestimate --json` ("status"); all count since start or the last ~/reset.
#   parts_received       measurement parts received (every kind, decodable or not)
#   parts_accepted       parts taken into a pending sample
#   samples_complete     samples whose three parts all arrived
#   samples_estimated    samples that produced an estimate (one output each)
#   incomplete_dropped   samples dropped with a part missing (too old, buffer full, overtaken)
#   late_parts           parts not newer than the last filtered sample (skipped)
#   duplicate_parts      a second part of one kind for a pending stamp (skipped)
#   nonfinite_parts      parts holding NaN/Inf (skipped: the sample stays incomplete)
#   bad_size_parts       parts with the wrong number of values or unreadable values/stamp
#   bad_name_parts       parts whose names do not match the mechanism's
#   bad_kind_parts       parts of an unknown kind
#   undecodable_parts    messages whose bytes could not be decoded
#   rejected_implausible samples beyond the angle plausibility gate (predicted through), or an
#                        initialisation refused (an angle > 100 rad from q*)
#   rejected_torque      torque parts beyond their bound (the last good torque stays held)
#   rejected_gated       updates rejected by the NIS gate (predicted through)
#   rejected_nan         updates the EKF rejected as non-finite (NaN parts are dropped first)
#   rejected_singular    updates rejected for a singular innovation covariance
#   cov_repaired         covariances that failed the Cholesky check and were repaired on their
#                        correlation matrix (flexobs_core.estimation.kalman's covariance promise; 0 expected)
#   initializations      filter (re-)initialisations, the first included; every one restores
#                        the observer and model (warm starts, caches) to their start-up state
#   stale_resets         re-initialisations after a gap > max_gap
#   divergences          steps where the filter diverged (non-finite state); re-initialises
#   step_errors          steps that failed otherwise (e.g. loop closure); re-initialises
#   time_jump_resets     resets after time_jump_parts consecutive late parts
#   rejection_resets     re-initialisations after max_rejections consecutive rejected samples
#                        (or a rejection right after an initialisation)
#   updates              measurement updates applied
#   predictions          prediction (time-propagation) steps kept
#   out_of_order         samples the observer refused as not newer than its time
#   ahead_predictions    predictions made ahead of the next sample (predict_ahead)
#   ahead_undone         predictions ahead undone (the next sample had another stamp)
#   resets               ~/reset calls since start (not zeroed by a reset)
#   rejected_stale       late_parts + duplicate_parts
#   incomplete_samples   = incomplete_dropped
#   events_fused         events fused: groups of parts of one stamp (a full sample or any subset)
#   partial_updates      measurement updates with a subset of the rows (one sensor's message)
#   torque_events        torque parts fused alone (an input change at their own stamp)
#   refiltered_parts     late parts within lag_window fused in order by re-filtering
#   refiltered_events    events re-fused for those re-filterings
#   future_parts         parts stamped more than future_tolerance ahead (skipped)
#   pending_overflow     waiting stamps released early because max_pending were waiting
#   stream_silences      times a stream fell silent (no part for sensor_timeout)
#   torque_stale_predictions  predictions on torques older than torque_timeout
#   clock_rejected_parts parts stamped farther than clock_tolerance from the node clock
