# flexobs controller node parameters (controller_node --ros-args --params-file controller.yaml).
# Every parameter is read-only (set at start) and validated: a bad value stops the node
# with an error naming it. Gains and filters are those of flexobs_core.control.ControllerGains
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
    # joint stiffness per ERLS coordinate [N m/rad]
    kp: [50.0, 50.0, 0.5]
    # joint damping per ERLS coordinate [N m s/rad]
    kd: [5.0, 5.0, 0.05]
    # damping of the tip elastic velocity, x and y [N s/m]
    d_el: [0.0, 0.0]
    # sign of the elastic damping torque J^T D v (+1: push the hubs with the tip's elastic
    # velocity, see flexobs_core.control) [1.0 | -1.0]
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
    # saturation per actuator [N m]
    tau_max: [5.0, 5.0, 0.5]
    # add the rigid computed torques of the semicircle
    feedforward: true
    # joint target: 'rigid' (inverse kinematics of the path) or 'nominal' (the model's flexible
    # response to the feedforward, tip error corrected) [rigid | nominal]
    target: "rigid"
    # integration step of the nominal response [s] [range 1e-06 .. 0.01]
    nominal_h: 0.0001
    # nominal response simulated past the motion [s] [range 0 .. 60]
    nominal_settle: 1.0
    # zero-phase low-pass of the nominal target [Hz]; 0 = off [range 0 .. 1000]
    nominal_cutoff_hz: 5.0
    # estimates older than this [s] stop the commands (NaN) [range 0.001 .. 60]
    stale_timeout: 0.05
    # period of the staleness check and of the NaN commands while stale [s] [range 0.001 .. 10]
    watchdog_period: 0.01
    # also treat estimates whose stamp is older than stale_timeout on this node's clock as stale
    check_stamp_age: true
    # the motion starts this long after the first estimate's stamp [s] [range 0 .. 3600]
    start_delay: 0.0
