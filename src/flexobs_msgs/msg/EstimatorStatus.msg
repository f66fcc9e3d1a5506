# Health and timing of the state estimator, published alongside FlexState.

# stamp: time of the last filter step; frame_id: unused ("").
std_msgs/Header header

# Innovation y - h(x_prior) of the last accepted update, in measurement units
# (same order as the measurement vector, e.g. curvatures in [1/m]).
float64[] innovation
# [-] normalised innovation squared y' S^-1 y of the last update (chi-square, dof = len(innovation)).
float64 nis
# [-] running mean of nis over the accepted updates.
float64 nis_mean

# Counters since start (or since the last filter reset).
uint64 updates             # measurement updates applied
uint64 predictions         # prediction (time-propagation) steps
uint64 rejected_nan        # measurements dropped because they held NaN/Inf
uint64 rejected_gated      # measurements dropped by the NIS (chi-square) gate
uint64 rejected_stale      # measurements dropped as older than the filter time
uint64 incomplete_samples  # samples missing some sensors (processed with what arrived or dropped)

float64 step_time_ms   # [ms] wall-clock time of the last predict+update step
float64 latency_ms     # [ms] filter output time minus measurement stamp (wall clock)
bool diverged          # true once the filter is judged diverged (e.g. NIS persistently out of bounds)
string filter_type     # e.g. "ekf"
