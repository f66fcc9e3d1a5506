"""Controller node: closes the loop on the estimate (issue 9).

A thin ROS adapter of :class:`flexobs_core.control.tracking.TrackingController` (default target
'planned': feedforward learned on the model, PD with gains from M_qq on the deviation of the
estimate from the planned estimate, active damping of the first elastic mode, saturation;
docs/controllers.md).

  /flexobs/joint_states    sensor_msgs/JointState       (sub) estimated q (position) [rad],
                           q_dot (velocity) [rad/s], by joint name
  /flexobs/state           flexobs_msgs/FlexState       (sub) tip_elastic [m],
                           tip_elastic_velocity [m/s] (global frame)
  /flexobs/torque_commands std_msgs/Float64MultiArray   (pub) one torque per actuator [N m],
                           in the mechanism's actuator order (T1, T2, T3): ros2_control
                           forward_command_controller convention; NaN = no command.  A command
                           answering an estimate names its stamp in layout.dim[0].label
                           ("stamp_ns=<int>", size 3, stride 3; the plant's lock-step pacing
                           matches on it); watchdog NaN commands have an empty layout

A command is computed when both estimates of one stamp have arrived (the estimator publishes
them together).  Trajectory time is the estimate stamp minus the stamp of the first estimate
(or ``start_delay`` later).  Stale estimates: a watchdog timer (``watchdog_period``) publishes
NaN for every actuator whenever no usable estimate was received for ``stale_timeout`` (wall
clock), and keeps doing so until fresh estimates arrive (the controller's filters restart
then).  An estimate whose stamp is already older than ``max_estimate_age`` on arrival is not
used (a loop that late cannot be compensated: commanding on it would destabilise the plant).
Latency: each command is computed for the plant sample at which it will act (the plant
latches the newest command when it publishes a sample), from the estimate's age on arrival.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

from flexobs_msgs.msg import FlexState
from flexobs_ros import interface as ifc
from flexobs_ros.lifecycle import destroy_on_failure
from flexobs_ros.node_main import run_node
from flexobs_ros.params import ParameterError, Spec, declare_all

_G = None


def _defaults():
    global _G
    if _G is None:
        from flexobs_core.control.tracking import ControllerGains
        _G = ControllerGains()
    return _G


def _specs():
    g = _defaults()
    return (
        Spec("mechanism", "", "mechanism YAML of the controller's model; empty = packaged six-bar"),
        Spec("motion_duration", 1.0, "duration of the semicircle to track [s] (the plant's "
             "reference motion_duration in open loop)", 0.1, 3600.0),
        Spec("motion_radius", 0.15, "radius of the semicircle of the tip [m]", 1e-3, 1.0),
        Spec("pd_bandwidth_hz", float(g.pd_bandwidth_hz), "target 'planned': bandwidth of the PD on the "
             "deviation of the estimate from the planned estimate, gains from the model: "
             "K = W M_qq W, D = 2 zeta W M_qq (W = 2 pi bandwidth diag(pd_scale)) [Hz]; 0 = off", 0.0, 100.0),
        Spec("pd_scale", [float(v) for v in g.pd_scale], "target 'planned': per-joint factor on "
             "pd_bandwidth_hz [-]"),
        Spec("pd_motion_scale", [float(v) for v in g.pd_motion_scale], "target 'planned': per-joint "
             "factor on the PD bandwidth during the motion, ramped to 1 over pd_motion_ramp after it "
             "(q3: 0, its estimate is off by 4-7 mrad in the fast motion, the feedforward alone "
             "tracks it) [-]"),
        Spec("pd_motion_ramp", float(g.pd_motion_ramp), "target 'planned': raised-cosine ramp of the "
             "PD from pd_motion_scale to 1 after the motion [s]", 0.0, 60.0),
        Spec("pd_damping_ratio", float(g.pd_damping_ratio), "target 'planned': damping ratio of the PD",
             0.0, 10.0),
        Spec("plan_iterations", int(g.plan_iterations), "target 'planned': learning iterations of the "
             "feedforward on the controller's model (0 = the rigid computed torques)", 0, 20),
        Spec("plan_cutoff_hz", float(g.plan_cutoff_hz), "target 'planned': zero-phase low-pass of the "
             "learning correction (below the first elastic mode) [Hz]", 0.1, 100.0),
        Spec("modal_highpass_hz", float(g.modal_highpass_hz), "target 'planned': high-pass of the damped "
             "mode's deviation from its planned bending (damp the vibration band only) [Hz]; 0 = off",
             0.0, 1e3),
        Spec("kp", [float(v) for v in g.kp], "targets 'rigid'/'nominal': joint stiffness per ERLS "
             "coordinate [N m/rad]"),
        Spec("kd", [float(v) for v in g.kd], "targets 'rigid'/'nominal': joint damping per ERLS "
             "coordinate [N m s/rad]"),
        Spec("d_el", [float(v) for v in g.d_el], "damping of the tip elastic velocity, x and y "
             "[N s/m]"),
        Spec("damping_sign", float(g.damping_sign), "sign of the elastic damping torque J^T D v "
             "(+1: push the hubs with the tip's elastic velocity, see flexobs_core.control.tracking)",
             choices=(1.0, -1.0)),
        Spec("k_comp", float(g.k_comp), "tip-deflection compensation gain (0 = off, 1 = full)",
             0.0, 1.5),
        Spec("comp_cutoff_hz", float(g.comp_cutoff_hz), "low-pass of the estimated tip deflection "
             "for the compensation [Hz]; 0 = off", 0.0, 1e4),
        Spec("qd_cutoff_hz", float(g.qd_cutoff_hz), "low-pass of the estimated joint rates in the "
             "D term [Hz]; 0 = off", 0.0, 1e4),
        Spec("vel_cutoff_hz", float(g.vel_cutoff_hz), "low-pass of the estimated tip elastic "
             "velocity in the damping term [Hz]; 0 = off", 0.0, 1e4),
        Spec("vel_highpass_hz", float(g.vel_highpass_hz), "high-pass of the estimated tip elastic "
             "velocity in the damping term (only the vibration, not the slow bending) [Hz]; 0 = off",
             0.0, 1e4),
        Spec("d_cutoff_hz", [float(v) for v in g.d_cutoff_hz], "per joint: two first-order "
             "low-passes on its D torque (keeps the loop latency from pumping the 40-160 Hz modes "
             "through the hubs) [Hz]; 0 = off (q3: its light link needs the phase)"),
        Spec("modal_gain", float(g.modal_gain), "active damping of the estimated first elastic mode: "
             "modal force -g eta_dot [1/s] (adds a damping ratio g / 2 omega); 0 = off", 0.0, 1e4),
        Spec("modal_weights", [float(v) for v in g.modal_weights], "per actuator: share of the modal "
             "damping (x its rigid inertia; 0 = that motor does none) [-]"),
        Spec("modal_mode", int(g.modal_mode), "elastic mode damped by modal_gain (1 = the lowest)", 1, 100),
        Spec("rigid_filter", bool(g.rigid_filter), "PD on the rigid-mode coordinates of the estimated "
             "reduced state (M_qq^-1 M_q. p: no elastic mode in them, so the PD cannot pump one over "
             "the loop latency) instead of the ERLS q"),
        Spec("sample_period", float(g.sample_dt), "period at which the plant latches commands [s] "
             "(the estimator's sample_dt)", 1e-4, 1.0),
        Spec("latency_compensation", True, "evaluate the law for the sample at which the command "
             "will act (next sample boundary after now + command_transit, at most max_latency_samples): "
             "trajectory time advanced, estimate extrapolated, modal oscillation phase-advanced"),
        Spec("command_transit", 5e-4, "expected time from publishing a command to the plant having "
             "it [s]", 0.0, 1.0),
        Spec("estimator_params_file", "", "the estimator's parameter file: the controller builds the "
             "same observer (nominal estimate, modal damping); empty = the estimator's defaults"),
        Spec("tau_max", [float(v) for v in g.tau_max], "saturation per actuator [N m]"),
        Spec("feedforward", bool(g.feedforward), "add the feedforward torques: target 'planned' the "
             "learned ones of the plan, else the rigid computed torques of the semicircle"),
        Spec("target", g.target, "'planned' (learned feedforward on the model + PD on the deviation "
             "from the planned estimate, flexobs_core.control.targets.PlannedMotion), 'rigid' (inverse kinematics "
             "of the path) or 'nominal' (the model's flexible response to the rigid feedforward)",
             choices=("planned", "rigid", "nominal")),
        Spec("nominal_h", float(g.nominal_h), "integration step of the nominal response [s]",
             1e-6, 1e-2),
        Spec("nominal_settle", float(g.nominal_settle), "nominal response simulated past the "
             "motion [s]", 0.0, 60.0),
        Spec("nominal_cutoff_hz", float(g.nominal_cutoff_hz), "zero-phase low-pass of the nominal "
             "target [Hz]; 0 = off", 0.0, 1e3),
        Spec("nominal_ff", bool(g.nominal_ff), "feed the nominal target's tip-error correction forward "
             "(rigid torques of the joint shift)"),
        Spec("nominal_estimate", bool(g.nominal_estimate), "add the estimator's own (noise-free) error "
             "along the plan to the target"),
        Spec("stale_timeout", 0.05, "no usable estimate for this long [s] stops the commands "
             "(NaN); until then the plant holds the last one", 1e-3, 60.0),
        Spec("watchdog_period", 0.01, "period of the staleness check and of the NaN commands "
             "while stale [s]", 1e-3, 10.0),
        Spec("max_estimate_age", 0.02, "an estimate whose stamp is older than this on arrival "
             "(node clock) is not used (no command: the plant holds the last one; stale_timeout "
             "without a usable one stops the commands): the loop cannot be compensated for more "
             "[s]; 0 = off", 0.0, 60.0),
        Spec("fixed_latency_samples", 0, "compensate exactly this many samples of latency instead of "
             "the estimate's age on the clock (1 with the plant's pacing=lockstep, whose stamps are "
             "not wall-clock); 0 = from the clock", 0, 1000),
        Spec("max_latency_samples", 10, "latency compensation never assumes more than this many "
             "samples", 1, 1000),
        Spec("start_delay", 0.0, "the motion starts this long after the first estimate's stamp "
             "[s]", 0.0, 3600.0),
        Spec("realtime_priority", 0, "SCHED_FIFO priority of the node's threads (1-98; 0 = normal "
             "scheduler): an estimate's wakeup preempts other work at once (flexobs_ros.realtime)",
             0, 98),
    )


class ControllerNode(Node):
    """See the module docstring."""

    @destroy_on_failure
    def __init__(self, **kwargs):
        super().__init__("flexobs_controller", **kwargs)
        self.p = p = declare_all(self, _specs())
        from flexobs_core.control.tracking import ControllerGains, TrackingController
        from flexobs_core.model.full_model import FullModel
        from flexobs_core.simulation.trajectory import ReferenceMotion
        try:
            model = FullModel(p["mechanism"] or None)
        except (OSError, ValueError) as e:
            raise ParameterError("mechanism", f"cannot load {p['mechanism'] or 'six-bar'!r}: {e}") from e
        n = model.n_q
        for name, size in (("kp", n), ("kd", n), ("tau_max", n), ("d_el", 2), ("d_cutoff_hz", n), ("pd_scale", n),
                           ("pd_motion_scale", n), ("modal_weights", n)):
            v = p[name]
            if len(v) != size or not all(math.isfinite(x) and x >= 0 for x in v):
                raise ParameterError(name, f"must be {size} finite values >= 0, got {list(v)}")
        if not all(x > 0 for x in p["tau_max"]):
            raise ParameterError("tau_max", "must be > 0")
        gains = ControllerGains(**{k: (list(p[k]) if isinstance(p[k], (list, tuple)) else p[k])
                                   for k in ControllerGains().to_dict() if k in p},
                                sample_dt=p["sample_period"])
        try:
            gains.validate(n)
        except ValueError as e:
            raise ParameterError(str(e).split("'")[1] if "'" in str(e) else "kp", str(e)) from None
        self.q_names = list(model.mech.q_names)
        self.actuators = [a.name for a in model.mech.actuators]
        self.n_act = len(self.actuators)
        ref = ReferenceMotion(model, radius=p["motion_radius"], duration=p["motion_duration"])
        observer = None
        if (gains.target in ("nominal", "planned") and gains.nominal_estimate) or gains.modal_gain > 0 \
                or gains.rigid_filter or gains.target == "planned":
            observer = self._observer(p["estimator_params_file"], p["mechanism"])
        self.ctl = TrackingController(model, ref, gains, observer=observer,
                                      modal_model=observer.model if observer is not None else None)
        self.n_p = observer.model.r if observer is not None else None
        self.lock = threading.Lock()
        self._js: dict[int, tuple] = {}       # stamp_ns -> (q, q_dot)
        self._fs: dict[int, tuple] = {}       # stamp_ns -> (tip_elastic, tip_elastic_velocity)
        self.t0_ns: int | None = None
        self.last_rx = None                   # monotonic time of the newest estimate
        self.last_stamp_ns = None
        self.stale = True
        self.n_commands = 0
        self.n_nan_commands = 0
        self.n_stale_events = 0
        self.n_bad = 0
        self.n_too_old = 0
        self.ages_ms: deque = deque(maxlen=100000)   # estimate age at pairing [ms]
        self.aheads_ms: deque = deque(maxlen=100000)  # latency compensated [ms]
        self._warm_up()
        # the two 500 Hz inputs through a take loop of their own (the rclpy executor costs
        # ~0.2 ms per message); the watchdog timer stays with the executor
        from flexobs_estimator.pump import SubscriptionPump
        self.pump = SubscriptionPump(self)
        self.sub_joints = self.pump.create_subscription(JointState, ifc.JOINT_STATES, self._on_joints,
                                                        ifc.CONTROLLER_IN_QOS)
        self.sub_state = self.pump.create_subscription(FlexState, ifc.STATE, self._on_state,
                                                       ifc.CONTROLLER_IN_QOS)
        self.pub = None

    def start(self) -> None:
        """Create the command publisher and start serving estimates. The publisher's
        appearance tells the plant (``wait_for_subscribers``, external input) that the
        controller is ready, so main() calls this after setting the real-time priority and
        freezing the heap (a full GC at FIFO priority while the plant runs held a core and
        this node's GIL for ~0.1 s: commands missed in the first samples)."""
        if self.pub is not None:
            return
        p = self.p
        self.pub = self.create_publisher(Float64MultiArray, ifc.TORQUE_COMMANDS, ifc.COMMAND_OUT_QOS)
        self.pump.start()
        self.create_timer(p["watchdog_period"], self._watchdog)
        self.get_logger().info(
            f"controller ready: {self.n_act} actuators {self.actuators}, semicircle "
            f"{p['motion_duration']:g} s, kp {list(p['kp'])}, kd {list(p['kd'])}, d_el {list(p['d_el'])}, "
            f"k_comp {p['k_comp']:g}, target {p['target']}, tau_max {list(p['tau_max'])}, "
            f"stale timeout {p['stale_timeout']:g} s")

    def _warm_up(self) -> None:
        """The law's first calls (lazy imports, caches, compiled kernels) and the command
        message, on a copy, before any estimate: none of it on the first samples' path."""
        import copy
        try:
            ctl = copy.deepcopy(self.ctl)
            q = np.asarray(ctl.target(0.0)[0], float)
            pp = (np.zeros(self.n_p), np.zeros(self.n_p)) if self.n_p is not None else (None, None)
            for k in range(3):
                tau = ctl.torque(2e-3 * k, q, np.zeros_like(q), np.zeros(2), np.zeros(2), *pp, ahead=2e-3)
            Float64MultiArray(data=[float(x) for x in tau], layout=MultiArrayLayout(dim=[
                MultiArrayDimension(label=ifc.command_stamp_label(0), size=len(tau), stride=len(tau))]))
        except Exception as e:  # noqa: BLE001 - not fatal: the real calls report real errors
            self.get_logger().warning(f"warm-up of the law failed: {type(e).__name__}: {e}")

    @staticmethod
    def _observer(path: str, mechanism: str):
        """The estimator's observer, from its parameter file (same reduced model, same tuning)."""
        from dataclasses import fields

        from flexobs_core.estimation.config import ConfigError, EstimatorConfig, make_core_observer
        values: dict = {}
        if path:
            import yaml
            try:
                doc = yaml.safe_load(open(path).read()) or {}
            except (OSError, yaml.YAMLError) as e:
                raise ParameterError("estimator_params_file", f"cannot read {path!r}: {e}") from e
            for v in doc.values():
                if isinstance(v, dict):
                    values.update(v.get("ros__parameters", {}) or {})
        known = {f.name for f in fields(EstimatorConfig)}
        values = {k: v for k, v in values.items() if k in known}
        values.setdefault("mechanism", mechanism)
        try:
            cfg = EstimatorConfig.from_dict(values)
            cfg.validate()
            return make_core_observer(cfg)
        except (ConfigError, ValueError) as e:
            raise ParameterError("estimator_params_file", str(e)) from e

    # ------------------------------------------------------------------ inputs
    def _on_joints(self, msg: JointState) -> None:
        try:
            idx = [list(msg.name).index(n) for n in self.q_names]
            q = np.array([msg.position[i] for i in idx], float)
            qd = np.array([msg.velocity[i] for i in idx], float)
        except (ValueError, IndexError):
            self.n_bad += 1
            self.get_logger().error(f"{self.sub_joints.topic_name}: need position and velocity of "
                                    f"{self.q_names}, got names {list(msg.name)}",
                                    throttle_duration_sec=1.0)
            return
        self._pair("js", _ns(msg.header.stamp), (q, qd))

    def _on_state(self, msg: FlexState) -> None:
        if len(msg.tip_elastic) != 2 or len(msg.tip_elastic_velocity) != 2:
            self.n_bad += 1
            self.get_logger().error(f"{self.sub_state.topic_name}: tip_elastic and tip_elastic_velocity must have "
                                    "2 values (x, y)", throttle_duration_sec=1.0)
            return
        pp = None
        if self.n_p is not None:
            if len(msg.p) != self.n_p or len(msg.p_dot) != self.n_p:
                self.n_bad += 1
                self.get_logger().error(f"{self.sub_state.topic_name}: p has {len(msg.p)} values, the controller's "
                                        f"reduced model {self.n_p}: is estimator_params_file the "
                                        "estimator's?", throttle_duration_sec=1.0)
                return
            pp = (np.array(msg.p, float), np.array(msg.p_dot, float))
        self._pair("fs", _ns(msg.header.stamp),
                   (np.array(msg.tip_elastic, float), np.array(msg.tip_elastic_velocity, float), pp))

    def _pair(self, kind: str, stamp: int, value: tuple) -> None:
        with self.lock:
            mine, other = (self._js, self._fs) if kind == "js" else (self._fs, self._js)
            if self.last_stamp_ns is not None and stamp <= self.last_stamp_ns:
                return                                   # old or duplicate
            mine[stamp] = value
            if stamp not in other:
                for d in (self._js, self._fs):           # bounded: drop the oldest unmatched
                    while len(d) > 20:
                        d.pop(min(d))
                return
            (q, qd), (u, v, pp) = (self._js.pop(stamp), self._fs.pop(stamp))
            for d in (self._js, self._fs):
                for s in [s for s in d if s < stamp]:
                    del d[s]
            age = (self.get_clock().now().nanoseconds - stamp) * 1e-6
            self.ages_ms.append(age)
            if self._too_old(stamp):
                self.n_too_old += 1
                return
            self.last_rx, self.last_stamp_ns = time.monotonic(), stamp
            if self.t0_ns is None:
                self.t0_ns = stamp + int(round(self.p["start_delay"] * 1e9))
            if self.stale:
                self.ctl.reset()
                if self.n_commands:
                    self.get_logger().info("estimates fresh again: commanding")
                self.stale = False
            t = (stamp - self.t0_ns) * 1e-9
            ahead = self._ahead(stamp) if self.p["latency_compensation"] else 0.0
            self.aheads_ms.append(ahead * 1e3)
            if t + ahead < 0:
                tau = np.full(self.n_act, np.nan)
            else:
                tau = self.ctl.torque(t, q, qd, v, u, *(pp or (None, None)), ahead=ahead)
            self._publish(tau, stamp)

    def _ahead(self, stamp: int) -> float:
        """Stamp -> start of the sample over which this command will act: the plant latches
        the newest command when it publishes a sample (stamps stamp + k T)."""
        T = self.p["sample_period"]
        if self.p["fixed_latency_samples"] > 0:
            return T * self.p["fixed_latency_samples"]
        lag = (self.get_clock().now().nanoseconds - stamp) * 1e-9 + self.p["command_transit"]
        return T * min(max(1, math.ceil(lag / T - 1e-9)), self.p["max_latency_samples"])

    def _too_old(self, stamp: int) -> bool:
        lim = self.p["max_estimate_age"]
        return lim > 0 and (self.get_clock().now().nanoseconds - stamp) * 1e-9 > lim

    # ------------------------------------------------------------------ outputs
    def _publish(self, tau, stamp: int | None = None) -> None:
        """``stamp``: the estimate's stamp this command answers, in ``layout.dim[0].label``
        (``stamp_ns=<int>``: the lock-step plant matches on it; forward-command controllers
        ignore the layout); None (watchdog NaN) = answers no sample."""
        m = Float64MultiArray()
        m.data = [float(x) for x in tau]
        if stamp is not None:
            m.layout.dim = [MultiArrayDimension(label=ifc.command_stamp_label(stamp), size=len(m.data),
                                                stride=len(m.data))]
        self.pub.publish(m)
        self.n_commands += 1
        if not np.all(np.isfinite(tau)):
            self.n_nan_commands += 1

    def _watchdog(self) -> None:
        with self.lock:
            now = time.monotonic()
            # last_rx is the arrival of the newest *used* estimate (too old ones are skipped:
            # no command, the plant holds the last one), so a lagging estimator stops the
            # commands only after stale_timeout, not at max_estimate_age
            fresh = self.last_rx is not None and now - self.last_rx <= self.p["stale_timeout"]
            if fresh:
                return
            if not self.stale:
                self.stale = True
                self.n_stale_events += 1
                self.get_logger().warning(
                    f"estimates stale (none newer than {self.p['stale_timeout']:g} s): "
                    "stopped commanding (NaN)")
            if self.last_rx is not None:                 # never commanded: stay silent
                self._publish(np.full(self.n_act, np.nan))

    def destroy_node(self):
        pump = getattr(self, "pump", None)
        if pump is not None:
            pump.stop()
        return super().destroy_node()

    def summary(self) -> str:
        a = np.array(self.ages_ms) if self.ages_ms else np.array([np.nan])
        return (f"commands {self.n_commands} (NaN {self.n_nan_commands}), stale events "
                f"{self.n_stale_events}, estimates too old {self.n_too_old}, saturated "
                f"{self.ctl.n_saturated}, bad inputs {self.n_bad}; estimate age at use [ms]: median "
                f"{np.nanmedian(a):.2f} p99 {np.nanpercentile(a, 99):.2f} max {np.nanmax(a):.2f}; "
                f"compensated latency [ms]: {self._hist()}")

    def _hist(self) -> str:
        if not self.aheads_ms:
            return "-"
        v, c = np.unique(np.round(np.array(self.aheads_ms), 1), return_counts=True)
        return ", ".join(f"{x:g} x{n}" for x, n in zip(v, c, strict=True))


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def main(args=None) -> int:
    # start(): only then the command publisher, the plant's start signal
    return run_node(ControllerNode, "flexobs_controller", args=args, summary=ControllerNode.summary)


if __name__ == "__main__":
    sys.exit(main())
