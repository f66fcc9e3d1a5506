# Health and timing of the state estimator, published alongside FlexState.

# stamp: time of the last filter step; frame_id: unused ("").
std_msgs/Header header

# Innovation y - h(x_prior) of the last accepted update, in measurement units
# (same order as the measurement vector, e.g. curvatures in [1/m]).
float64[] innovation
# Innovation covariance S = D P D^T + R of that update (paper eq. 14), row-major n x n with
# n = len(innovation) (same order as innovation; entry (i, j) at i * n + j), in the product of
# the two rows' measurement units (e.g. [rad^2], [rad/m], [1/m^2]); NaN in the rows and columns
# of entries that update did not carry (NaN in innovation), all NaN before the first update.
# nis = innovation' S^-1 innovation over the carried entries.
float64[] innovation_covariance
# [-] normalised innovation squared y' S^-1 y of the last update (chi-square, dof = len(innovation)).
float64 nis
# [-] running mean of nis over the accepted updates.
float64 nis_mean

# Counters since start (or since the last filter reset): flexobs_core.estimation.COUNTERS, the
# one list (the same names and values in /diagnostics and `./flexobs reestimate --json`;
# meanings there and in the estimator YAML).
uint64 updates             # measurement updates applied
uint64 predictions         # prediction (time-propagation) steps kept
uint64 rejected_nan        # updates the EKF rejected as non-finite (NaN/Inf parts: nonfinite_parts)
uint64 rejected_gated      # updates dropped by the NIS (chi-square) gate
uint64 rejected_stale      # late_parts + duplicate_parts
uint64 incomplete_samples  # = incomplete_dropped (samples dropped with a part missing)
uint64 parts_received
uint64 parts_accepted
uint64 samples_complete
uint64 samples_estimated
uint64 incomplete_dropped
uint64 late_parts
uint64 duplicate_parts
uint64 nonfinite_parts
uint64 bad_size_parts
uint64 bad_name_parts
uint64 bad_kind_parts
uint64 undecodable_parts
uint64 rejected_implausible
uint64 rejected_torque
uint64 rejected_singular
uint64 cov_repaired
uint64 initializations
uint64 stale_resets
uint64 divergences
uint64 step_errors
uint64 time_jump_resets
uint64 rejection_resets
uint64 out_of_order
uint64 ahead_predictions
uint64 ahead_undone
uint64 resets
# asynchronous multirate fusion (issue #17; flexobs_core.estimation.FUSION_COUNTERS)
uint64 events_fused              # events fused: groups of parts of one stamp (a full sample or any subset)
uint64 partial_updates           # measurement updates with a subset of the rows (one sensor's message)
uint64 torque_events             # torque parts fused alone (an input change at their own stamp)
uint64 refiltered_parts          # late parts within lag_window fused in order by re-filtering
uint64 refiltered_events         # events re-fused for those re-filterings
uint64 future_parts              # parts stamped more than future_tolerance ahead (skipped)
uint64 pending_overflow          # waiting stamps released early (max_pending were waiting)
uint64 stream_silences           # times a stream fell silent (no part for sensor_timeout)
uint64 torque_stale_predictions  # predictions on torques older than torque_timeout
uint64 clock_rejected_parts      # parts stamped farther than clock_tolerance from the node clock

float64 step_time_ms   # [ms] wall-clock time of the last predict+update step
float64 latency_ms     # [ms] filter output time minus measurement stamp (wall clock)
bool diverged          # true once the filter is judged diverged (e.g. NIS persistently out of bounds)
# true when this estimate was computed from a sample missing a part that the streams sharing its
# stamp usually carry (waited for up to fusion_window, then fused with the rows that came; the
# incomplete_dropped count): should the part come later it is re-filtered in, and the estimates
# from then on are those of the complete sample, this one is superseded
bool partial
string filter_type     # e.g. "ekf"
