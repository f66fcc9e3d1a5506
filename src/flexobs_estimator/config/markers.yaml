# flexobs marker node parameters (marker_node --ros-args --params-file markers.yaml): the
# deformed mechanism on /flexobs/markers (visualization_msgs/MarkerArray) for RViz / Foxglove.
# Every parameter is read-only (set at start) and validated: a bad value stops the node with an
# error naming it. `/**` applies to any node name. See flexobs_estimator/marker_node.py.
/**:
  ros__parameters:
    # mechanism YAML of the estimate (the estimator's `mechanism`); empty = packaged six-bar
    mechanism: ""
    # magnification of the elastic displacements in the drawing (they are micrometres to
    # millimetres); 1 = true size [range -1e+06 .. 1e+06]
    deformation_scale: 200.0
    # marker arrays per second at most [Hz]; 0 = off (nothing subscribed or published)
    # [range 0 .. 500]
    marker_rate: 30.0
    # centre-line points per finite element [range 1 .. 64]
    samples_per_element: 8
    # also draw /flexobs/truth (ns truth/*) when it is published
    show_truth: true
    # also draw the estimate's rigid ERLS (ns estimate/erls)
    show_erls: true
    # draw the tip's covariance ellipse (ns estimate/tip_covariance)
    show_covariance: true
    # the ellipse is this many sigma [range 0.1 .. 10]
    covariance_sigma: 2.0
    # width of the link lines [m] [range 1e-05 .. 1]
    line_width: 0.006
    # diameter of the joint and tip spheres [m] [range 1e-05 .. 1]
    joint_size: 0.016
    # seconds a marker stays without a refresh; 0 = forever [range 0 .. 3600]
    lifetime: 0.5
    # frame of the markers (the estimator's frame_id)
    frame_id: "world"
