# Bending curvature measured by strain gauges on the flexible links (one sample of all sensors).
# Curvature is what a gauge pair on a beam measures: kappa = eps / c, with eps the bending
# strain at the surface and c the distance of the gauge from the neutral axis.

# stamp: time the sample was taken (sensor time, not publish time).
# frame_id: the mechanism's name (each sensor has its own link frame, named by names[i]).
std_msgs/Header header

# Sensor names, one per entry of curvature (e.g. "link2_sg0"); same order as curvature.
string[] names

# [1/m] bending curvature at each sensor, in the plane of motion.
# Positive = counter-clockwise bending seen in the sensor's link frame
# (x along the undeformed link, z out of the plane of motion).
float64[] curvature
