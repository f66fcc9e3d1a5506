# State estimate of a planar flexible-link mechanism from the reduced-order observer
# (modified Craig-Bampton model, Palomba et al. 2018). Filter state x = [p; p_dot].

# stamp: time the estimate refers to (time of the last measurement folded in).
# frame_id: global (ground) frame in which tip_* are expressed.
std_msgs/Header header

# Reduced coordinates p (Craig-Bampton: boundary/rigid dofs, then retained modal amplitudes).
# Units per coordinate: [rad] for angular dofs, [m] for translational dofs, [-] for modal amplitudes.
string[] p_names
float64[] p
# Time derivative of p, same order: [rad/s], [m/s] or [1/s].
float64[] p_dot

# ERLS (equivalent rigid-link system) coordinates q, e.g. joint angles, and their rates.
string[] q_names
float64[] q          # [rad]
float64[] q_dot      # [rad/s]

# Elastic part of the tip (end-effector) displacement, i.e. actual tip position minus the
# ERLS tip position, in the global frame (header.frame_id). Names e.g. "tip_x", "tip_y".
string[] tip_names
float64[] tip_elastic            # [m], global frame
float64[] tip_elastic_velocity   # [m/s], global frame

# Covariance of the filter state [p; p_dot], row-major, length state_dim^2.
# Units are the products of the units of the corresponding entries of [p; p_dot].
float64[] covariance
# Dimension of the filter state [p; p_dot] (= 2 * len(p)).
uint32 state_dim
