"""Estimator node: the plant's measurement streams in, the flexible state out.

A thin ROS wrapper of :class:`flexobs_core.estimation.estimator.EstimatorCore` (robot_localization
style: all numerics and all stream bookkeeping live in the ROS-free core; this file only
converts messages).  Per filtered sample it publishes, stamped with the measurement stamp:

  /flexobs/state            flexobs_msgs/FlexState          reduced state, covariance, q, q_dot, tip
  /flexobs/joint_states     sensor_msgs/JointState          estimated q (position), q_dot (velocity)
  /flexobs/tip_pose         geometry_msgs/PoseWithCovarianceStamped  end effector (rigid + elastic)
  /flexobs/estimator_status flexobs_msgs/EstimatorStatus    counters, NIS, step time, latency
and at ``diagnostics_period``: /diagnostics (diagnostic_msgs/DiagnosticArray).
Service ~/reset (std_srvs/Trigger): the filter re-initialises on the next complete sample
(not created with ``read_only: true``: a monitoring instance nobody may reset).
Counters: flexobs_core.estimation.config.COUNTERS, the same names and values in EstimatorStatus and
/diagnostics.
Inputs (best effort, keep last ``sensor_qos_depth``): /flexobs/joint_angles (JointState,
position), /flexobs/curvatures (CurvatureArray), /flexobs/measured_torques (JointState, effort;
or /flexobs/applied_torques with ``torque_input: applied``); with ``measurement_inputs:
joint_states`` (or ``both``) ros2_control's ``joint_states_topic`` instead of (beside) the angle
and torque topics (:mod:`.joint_states_input`).  Each message is fused at its own stamp, any
rate, any subset (flexobs_core.estimation.estimator: asynchronous multirate fusion, issue #17).  Outputs
per update, or with ``publish_rate`` > 0 at that rate, predicted to the node clock's time; with
``coalesce_outputs`` only the newest of each batch the pump takes at once (a node behind).
"""
from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from flexobs_core.estimation.config import COUNTERS, ConfigError, EstimatorConfig
from flexobs_core.estimation.estimator import EstimatorCore
from flexobs_msgs.msg import CurvatureArray, EstimatorStatus, FlexState
from flexobs_ros import interface as ifc
from flexobs_ros.lifecycle import destroy_on_failure
from flexobs_ros.node_main import run_node
from flexobs_ros.params import ParameterError, Spec, declare_all

from .cdr import CdrError, stamped_arrays
from .cdr_out import OutputEncoder
from .joint_states_input import JointStatesInput
from .pump import SubscriptionPump

_D = EstimatorConfig()

CORE_PARAMS = (
    Spec("filter", _D.filter, "observer: 'reduced' (modified Craig-Bampton, the paper's) or 'full' "
         "(full-order baseline, slow)", choices=("reduced", "full")),
    Spec("mechanism", _D.mechanism, "mechanism YAML of the nominal model; empty = packaged six-bar"),
    Spec("sample_dt", float(_D.sample_dt), "nominal measurement period [s]", 1e-4, 1.0),
    Spec("n_substeps", int(_D.n_substeps), "RK4 substeps per measurement period (predictor 'auto': "
         "at least this many, more when the reduced model's highest mode needs them)", 1, 1000),
    Spec("predictor", _D.predictor, "prediction: 'rk4' (paper), 'll' (local linearisation), "
         "'auto' (reduced filter: rk4 with enough substeps, reduction.rk4_plan; full filter: rk4 "
         "if stable, else ll)", choices=("rk4", "ll", "auto")),
    Spec("backend", _D.backend, "EKF interval: 'numba' (compiled kernels), 'python' (numpy "
         "reference), 'auto' (numba when the model allows)", choices=("numba", "python", "auto")),
    Spec("q_model", float(_D.q_model), "Q: model-error spectral density on the elastic "
         "accelerations", 1e-20, 1e6),
    Spec("q_model_rigid", float(_D.q_model_rigid), "Q: same on the ERLS accelerations "
         "[(rad/s^2)^2 s]", 1e-20, 1e6),
    Spec("sigma_scale_R", float(_D.sigma_scale_R), "R = diag((scale x Table-3 sigma)^2)", 1e-6, 1e6),
    Spec("p0_q", float(_D.p0_q), "initial std of q [rad]", 1e-12, 10.0),
    Spec("p0_u", float(_D.p0_u), "initial std of the elastic coordinates", 1e-12, 10.0),
    Spec("p0_rate", float(_D.p0_rate), "initial std of the rates", 1e-12, 100.0),
    Spec("gate", float(_D.gate), "NIS (chi-square) gate on updates; 0 = off", 0.0, 1e9),
    Spec("max_gap", float(_D.max_gap), "a longer gap between samples [s] re-initialises the "
         "filter", 1e-4, 3600.0),
    Spec("torque_filter_hz", float(_D.torque_filter_hz), "low-pass of the measured torques [Hz]; "
         "0 = off (paper)", 0.0, 1e4),
    Spec("torque_input", _D.torque_input, "torques fed to the filter: 'measured' "
         "(/flexobs/measured_torques, the paper) or 'applied' (/flexobs/applied_torques: the torque "
         "the plant applied, i.e. the command, in a closed loop)", choices=("measured", "applied")),
    Spec("applied_torque_sigma_scale", float(_D.applied_torque_sigma_scale), "torque_input 'applied': "
         "Q uses this x Table-3 sigma_T as the input's noise (the drive's error on the command)", 0.0, 10.0),
    Spec("max_pending", int(_D.max_pending), "incomplete samples kept waiting for their parts", 1, 1000),
    Spec("reset_on_divergence", bool(_D.reset_on_divergence), "re-initialise after a divergence"),
    Spec("time_jump_parts", int(_D.time_jump_parts), "consecutive parts out of the accepted time "
         "range (older than the re-filtering window or too far ahead), stamps not decreasing among "
         "themselves, taken as time having jumped (a bag replayed, a clock stepped): reset", 1, 100000),
    Spec("converged_window", int(_D.converged_window), "accepted updates in the convergence NIS "
         "window", 1, 100000),
    Spec("converged_nis_factor", float(_D.converged_nis_factor), "converged: window mean NIS < "
         "factor x dim(y)", 1e-3, 1e6),
    Spec("max_joint_rate", float(_D.max_joint_rate), "angle plausibility gate [rad/s]: a sample whose "
         "angles moved more than this x dt + angle_gate_sigma x sqrt(P_qq + R_qq) from the estimate "
         "is not used (predicted through); 0 = off", 0.0, 1e6),
    Spec("angle_gate_sigma", float(_D.angle_gate_sigma), "k of the plausibility gate's k-sigma term",
         0.0, 1e6),
    Spec("max_torque", float(_D.max_torque), "torque bound [N m] of actuators without a mechanism "
         "torque_limit (with one: that + 6 Table-3 sigma_T); beyond it the last good torque stays "
         "held; 0 = no bound", 0.0, 1e9),
    Spec("max_rejections", int(_D.max_rejections), "consecutive rejected samples (gates) after "
         "which the filter re-initialises from the measurement", 1, 100000),
    # asynchronous multirate fusion (issue #17; flexobs_core.estimation.estimator, module docstring)
    Spec("fusion_window", float(_D.fusion_window), "[s] of stamp time a part waits for the parts "
         "of the same stamp from streams that usually share its stamps; beyond it a part is fused "
         "late (lag_window)", 0.0, 10.0),
    Spec("wait_for_late_streams", bool(_D.wait_for_late_streams), "a stream delivered more than "
         "fusion_window behind the newest stamp is waited for that long (at most lag_window) while "
         "it stays behind: no re-filtering per sample under a sustained skew (off: see "
         "docs/fusion.md)"),
    Spec("lag_window", float(_D.lag_window), "[s] a part older than the last fused event but "
         "within this of the newest stamp is fused in order by re-filtering; older ones are "
         "late_parts; 0 = no re-filtering", 0.0, 10.0),
    Spec("max_history", int(_D.max_history), "fused events kept for re-filtering (bounds memory "
         "and the CPU one late part can cost)", 1, 100000),
    Spec("sensor_timeout", float(_D.sensor_timeout), "[s] a stream without a part for this long "
         "(stamp time) is silent: reported (diagnostics WARN), not waited for", 1e-4, 3600.0),
    Spec("torque_timeout", float(_D.torque_timeout), "[s] torques older than this are stale: the "
         "last stays held, Q per torque_stale_sigma and torque_stale_growth", 1e-4, 3600.0),
    Spec("torque_stale_sigma", float(_D.torque_stale_sigma), "[N m] std of the unknown torque "
         "change while torques are stale, if above the channel's sigma_T; 0 = its own sigma_T",
         0.0, 1e6),
    Spec("torque_stale_growth", float(_D.torque_stale_growth), "[1/s] while torques are stale "
         "their variance grows as a random walk from the held torque's stamp: sigma^2 (1 + this x "
         "age), per channel (its sigma_T or torque_stale_sigma), through the input matrix into Q; "
         "0 = constant", 0.0, 1e6),
    Spec("future_tolerance", float(_D.future_tolerance), "[s] a part stamped more than this after "
         "the newest accepted stamp is rejected (future_parts), not obeyed", 1e-3, 1e9),
    Spec("sensor_sigma", _D.sensor_sigma, "'name=sigma, ...': noise std of these channels (angle "
         "sensors, curvatures, actuators by the mechanism's names) instead of the mechanism file's: "
         "your encoders', your strain DAQ's; empty = the file's"),
)
NODE_PARAMS = (
    Spec("frame_id", "world", "fixed (ground) frame of /flexobs/state tip_* and /flexobs/tip_pose"),
    Spec("sensor_qos_depth", 500, "keep-last depth of the best-effort measurement subscriptions "
         "(absorbs bursts of a late plant)", 1, 1000),
    Spec("diagnostics_period", 1.0, "period of /diagnostics [s]", 0.05, 60.0),
    Spec("publish_covariance", True, "fill FlexState.covariance (state_dim^2 values)"),
    Spec("predict_ahead", True, "after publishing a sample, predict to the next nominal stamp "
         "(the next sample then only needs the correction: lower latency, same numbers)"),
    Spec("coalesce_outputs", False, "publish per update (publish_rate 0) only the newest estimate "
         "of each batch of messages taken at once (more than one only when the node is behind: "
         "the backlog's estimates are computed, the older ones not published; counted, "
         "/diagnostics coalesced_outputs): bounded latency when publishing is what it cannot keep "
         "up with"),
    Spec("read_only", False, "no ~/reset service: nobody can reset this estimator (a monitor)"),
    Spec("realtime_priority", 0, "SCHED_FIFO priority of the node's threads (1-98; 0 = normal "
         "scheduler): wakeups preempt other work at once (flexobs_ros.realtime)", 0, 98),
    Spec("clock_tolerance", 0.0, "[s] a measurement stamped farther than this from the node's "
         "clock (use_sim_time respected) is rejected (clock_rejected_parts), not obeyed; 0 = off "
         "(a bag played without use_sim_time carries its old stamps)", 0.0, 1e9),
    Spec("publish_rate", 0.0, "[Hz] 0 = publish on every update (each message fused); > 0 = "
         "publish at this rate the estimate predicted to the node clock's time (use_sim_time "
         "respected), robot_localization's frequency + predict_to_current_time", 0.0, 10000.0),
    Spec("measurement_inputs", "flexobs", "where angles and torques come from: 'flexobs' (the "
         "three flexobs topics), 'joint_states' (ros2_control's joint_state_broadcaster topic: "
         "positions = angles, efforts = torques if joint_states_effort; curvatures from "
         "/flexobs/curvatures), 'both'", choices=("flexobs", "joint_states", "both")),
    Spec("joint_states_topic", "/joint_states", "the sensor_msgs/JointState topic of "
         "measurement_inputs 'joint_states'/'both' (all robot joints; others than the mapped ones "
         "ignored)"),
    Spec("joint_states_angles", "", "'robot_joint=sensor, ...': which joint's position is each "
         "angle sensor of the mechanism; empty = the same names"),
    Spec("joint_states_effort", True, "take the torques from the joint_states efforts (false: from "
         "the torque topic of torque_input)"),
    Spec("joint_states_efforts", "", "'robot_joint=actuator, ...': which joint's effort is each "
         "actuator's torque; empty = the same names"),
)
PARAMS = CORE_PARAMS + NODE_PARAMS

class EstimatorNode(Node):
    """See the module docstring."""

    @destroy_on_failure
    def __init__(self, **kwargs):
        super().__init__("flexobs_estimator", **kwargs)
        self.p = p = declare_all(self, PARAMS)
        try:
            self.core = EstimatorCore(EstimatorConfig(**{s.name: p[s.name] for s in CORE_PARAMS}))
        except ConfigError as e:
            raise ParameterError(e.name, str(e).split(": ", 1)[-1]) from None
        warm = self.core.warm_up()
        info = self.core.info()
        self.info = info
        self.joint_names = info["q_names"]
        self.encoder = OutputEncoder(info, p["frame_id"], p["publish_covariance"])
        self.pub_state = self.create_publisher(FlexState, ifc.STATE, ifc.ESTIMATE_QOS)
        self.pub_joints = self.create_publisher(JointState, ifc.JOINT_STATES, ifc.ESTIMATE_QOS)
        self.pub_tip = self.create_publisher(PoseWithCovarianceStamped, ifc.TIP_POSE, ifc.ESTIMATE_QOS)
        self.pub_status = self.create_publisher(EstimatorStatus, ifc.ESTIMATOR_STATUS, ifc.ESTIMATE_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, ifc.DIAGNOSTICS, ifc.DIAGNOSTICS_DEPTH)
        sensor_qos = ifc.best_effort(p["sensor_qos_depth"])
        # the three measurement streams are served by a pump thread (pump.py: the executor's
        # per-message overhead is too large at 1500 msg/s); services and timers by the executor
        self.lock = threading.Lock()
        self._coalesce = bool(p["coalesce_outputs"]) and p["publish_rate"] <= 0
        self._held_out = None                         # coalesce_outputs: the newest not published
        self.n_coalesced = 0                          # outputs not published (a newer one was)
        self.pump = SubscriptionPump(self, self._publish_held if self._coalesce else None)
        self._sensor_qos = sensor_qos
        self._inputs_open = False
        self._on_update = p["publish_rate"] <= 0     # publish per update, else on the rate timer
        self._clock_tol_ns = int(round(p["clock_tolerance"] * 1e9))
        self._rate_timer = None
        self.n_rate_skipped = 0                       # rate ticks with nothing to publish
        self.joint_states = None
        if p["measurement_inputs"] != "flexobs":
            try:
                self.joint_states = JointStatesInput(
                    self.core.expected["angles"], self.core.expected["torques"], p["joint_states_angles"],
                    p["joint_states_efforts"], p["joint_states_effort"])
            except ValueError as e:
                name = str(e).split(" ", 1)[0].rstrip(":")
                raise ParameterError(name if name in p else "joint_states_angles", str(e)) from None
        self.reset_service = None if p["read_only"] else self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_timer(p["diagnostics_period"], self._publish_diagnostics)
        self._lat_window: deque[float] = deque(maxlen=5000)   # since the last diagnostics
        self._n_out_window = 0
        self._t_window = time.monotonic()
        self._last_counts: dict = {}
        self._last_error_logged = ""
        self.latency_ms = math.nan
        self.get_logger().info(
            f"estimator ready: filter {info['filter_type']} ({info['predictor_detail']}), state dim "
            f"{info['state_dim']}, inputs {info['angle_names']} {info['curvature_names']} "
            f"{info['torque_names']} (warm-up {warm:.1f} s)")

    # ------------------------------------------------------------------ inputs
    def open_inputs(self) -> None:
        """Subscribe to the three measurement streams (once). Their appearance is what the
        plant waits for before its clock starts (``wait_for_subscribers``), so a live node
        opens them in :meth:`start`, after main() has set its real-time priority and frozen
        its heap: a full GC at FIFO priority once the plant runs would hold a core (and this
        node's GIL) for ~0.1 s. The offline re-estimation opens them without a pump."""
        if self._inputs_open:
            return
        self._inputs_open = True
        # taken raw and read by cdr.py (cheaper than building rclpy messages)
        mode = self.p["measurement_inputs"]
        streams = [("curvatures", CurvatureArray, ifc.CURVATURES, *stamped_arrays(CurvatureArray, "curvature"))]
        if mode != "joint_states":
            streams.append(("angles", JointState, ifc.JOINT_ANGLES, *stamped_arrays(JointState, "position")))
        if mode != "joint_states" or not self.p["joint_states_effort"]:
            streams.append(("torques", JointState, ifc.TORQUE_TOPICS[self.p["torque_input"]],
                            *stamped_arrays(JointState, "effort")))
        for kind, mtype, topic, parser, field in streams:
            self.pump.create_subscription(mtype, topic, self._raw_callback(kind, parser, field),
                                          self._sensor_qos, raw=True)
        if self.joint_states is not None:
            self.pump.create_subscription(JointState, self.p["joint_states_topic"],
                                          self._joint_states_callback(JointState),
                                          self._sensor_qos, raw=True)

    def start(self) -> None:
        """Open the inputs and start taking measurements (the pump thread); with a
        ``publish_rate``, the timer that publishes the predicted estimate."""
        self.open_inputs()
        if self.p["publish_rate"] > 0 and self._rate_timer is None:
            self._rate_timer = self.create_timer(1.0 / self.p["publish_rate"], self._publish_predicted)
        self.pump.start()

    def _publish_predicted(self) -> None:
        """publish_rate: the estimate predicted to now (node clock), if there is one."""
        now = self.get_clock().now().nanoseconds
        with self.lock:
            out = self.core.predict_to(now)
            if out is None:
                self.n_rate_skipped += 1
                return
            try:
                self._publish(out)
            except Exception as e:  # noqa: BLE001 - e.g. publishing while shutting down
                if self.context.ok():
                    self.get_logger().error(f"output failed: {type(e).__name__}: {e}",
                                            throttle_duration_sec=1.0)

    def stop(self) -> None:
        self.pump.stop()

    def _raw_callback(self, kind, parser, field):
        def cb(data: bytes) -> None:
            try:
                stamp, names, arrays = parser.parse(data)
            except CdrError as exc:
                self._undecodable(kind, exc)
                return
            self._on(kind, stamp, names, arrays[field])
        return cb

    def _joint_states_callback(self, msg_class):
        parser, i_pos = stamped_arrays(msg_class, "position")
        i_eff = stamped_arrays(msg_class, "effort")[1]

        def cb(data: bytes) -> None:
            try:
                stamp, names, arrays = parser.parse(data)
                pos, eff = arrays[i_pos], arrays[i_eff]
            except CdrError as exc:
                self._undecodable("angles", exc)
                return
            for kind, nm, values in self.joint_states.parts(names, pos, eff):
                self._on(kind, stamp, nm, values)
        return cb

    def _undecodable(self, kind: str, exc: CdrError) -> None:
        """A part whose bytes do not parse: counted (``undecodable_parts``) and skipped."""
        with self.lock:
            self.core.reject(kind)

    def _on(self, kind, stamp_ns: int, names, values) -> None:
        if self._clock_tol_ns and abs(stamp_ns - self.get_clock().now().nanoseconds) > self._clock_tol_ns:
            with self.lock:
                self.core.reject_clock(kind)
            self.get_logger().warning(f"{kind} stamped {stamp_ns * 1e-9:.3f} s: more than clock_tolerance "
                                      f"{self.p['clock_tolerance']:g} s from the node clock: rejected",
                                      throttle_duration_sec=5.0)
            return
        with self.lock:
            try:
                outs = self.core.add(kind, stamp_ns, names, values)
                if self._coalesce:
                    if outs:
                        self.n_coalesced += len(outs) - 1 + (self._held_out is not None)
                        self._held_out = outs[-1]
                elif self._on_update:
                    for out in outs:
                        self._publish(out)
                    if outs and self.p["predict_ahead"]:
                        self.core.predict_ahead()
            except Exception as e:  # noqa: BLE001 - e.g. publishing while shutting down
                if self.context.ok():
                    self.get_logger().error(f"output failed: {type(e).__name__}: {e}",
                                            throttle_duration_sec=1.0)
                return
            err = self.core.last_error
        if err and err != self._last_error_logged:
            self._last_error_logged = err
            self.get_logger().error(f"filter step failed: {err}")

    def _publish_held(self) -> None:
        """coalesce_outputs: after the pump drained its queues, the newest estimate of the batch."""
        with self.lock:
            out, self._held_out = self._held_out, None
            if out is None:
                return
            try:
                self._publish(out)
                if self.p["predict_ahead"]:
                    self.core.predict_ahead()
            except Exception as e:  # noqa: BLE001 - e.g. publishing while shutting down
                if self.context.ok():
                    self.get_logger().error(f"output failed: {type(e).__name__}: {e}",
                                            throttle_duration_sec=1.0)

    def _on_reset(self, request, response):
        with self.lock:
            self.core.reset()
            self._last_counts = {}
        self.get_logger().info("filter reset by ~/reset: re-initialising on the next sample")
        response.success = True
        response.message = "filter reset; it re-initialises on the next complete sample"
        return response

    # ------------------------------------------------------------------ outputs
    def _publish(self, out: dict) -> None:
        # written straight as CDR bytes (cdr_out.py: templates patched per sample), the same
        # bytes as rosbags' serialize_cdr of the messages built field by field
        enc = self.encoder
        self.pub_state.publish(enc.flex_state(out))
        if enc.wall_clock:
            now_ns = self.get_clock().now().nanoseconds
            self.latency_ms = lat = (now_ns - out["stamp_ns"]) * 1e-6
        else:   # offline (re-estimation): no wall clock, latency written as 0
            self.latency_ms = lat = 0.0
        self.pub_joints.publish(enc.joint_state(out))
        self.pub_tip.publish(enc.tip_pose(out))
        self.pub_status.publish(enc.status(out, self.core.status_brief(), lat))
        self._lat_window.append(lat)
        self._n_out_window += 1

    def _publish_diagnostics(self) -> None:
        with self.lock:
            s = self.core.status()
            now = time.monotonic()
            span = max(now - self._t_window, 1e-9)
            rate = self._n_out_window / span
            lat = np.array(self._lat_window) if self._lat_window else np.array([math.nan])
            self._lat_window.clear()
            self._n_out_window, self._t_window = 0, now
        watch = ("incomplete_dropped", "late_parts", "duplicate_parts", "nonfinite_parts",
                 "bad_size_parts", "bad_name_parts", "undecodable_parts", "divergences", "step_errors",
                 "stale_resets", "rejected_implausible", "rejected_torque", "rejected_gated",
                 "rejection_resets", "future_parts", "pending_overflow", "stream_silences",
                 "time_jump_resets", "clock_rejected_parts")
        new = {k: s[k] - self._last_counts.get(k, 0) for k in watch}
        self._last_counts = {k: s[k] for k in watch}
        d = DiagnosticStatus(name=f"{self.get_name()}: filter", hardware_id=self.info["filter_type"])
        if s["diverged"] or new["divergences"] or new["step_errors"]:
            d.level, d.message = DiagnosticStatus.ERROR, "diverged" if s["diverged"] or new["divergences"] \
                else f"filter step errors: {s['last_error']}"
        elif rate == 0:
            d.level, d.message = DiagnosticStatus.STALE, "no complete samples"
        elif any(new.values()) or not s["converged"] or s["silent_streams"] or s["torques_stale"]:
            bad = [f"{k} +{v}" for k, v in new.items() if v]
            bad += [f"{k} silent" for k in s["silent_streams"]]
            if s["torques_stale"] and "torques" not in s["silent_streams"]:
                bad.append("torques stale")
            d.level = DiagnosticStatus.WARN
            d.message = ", ".join(bad + ([] if s["converged"] else ["not converged"]))
        else:
            d.level, d.message = DiagnosticStatus.OK, "converged"
        d.level = bytes([d.level]) if isinstance(d.level, int) else d.level
        values = {"rate_hz": f"{rate:.1f}",
                  "latency_ms_median": f"{np.median(lat):.3f}",
                  "latency_ms_p99": f"{np.percentile(lat, 99):.3f}",
                  "latency_ms_max": f"{np.max(lat):.3f}",
                  "step_ms_median": f"{s['step_ms_median']:.3f}",
                  "step_ms_p99": f"{s['step_ms_p99']:.3f}",
                  "nis": f"{s['nis']:.3f}", "nis_mean": f"{s['nis_mean']:.3f}",
                  "nis_window_mean": f"{s['nis_window_mean']:.3f}",
                  "converged": str(s["converged"]).lower(),
                  "ever_converged": str(s["ever_converged"]).lower(),
                  "diverged": str(s["diverged"]).lower(),
                  "filter_type": s["filter_type"],
                  "silent_streams": ",".join(s["silent_streams"]),
                  "joint_states_missing": str(self.joint_states.missing_joints if self.joint_states else 0),
                  "rate_ticks_skipped": str(self.n_rate_skipped),
                  "coalesced_outputs": str(self.n_coalesced),
                  "torques_stale": str(s["torques_stale"]).lower()}
        for k in (*COUNTERS, "pending"):   # every counter, the names of EstimatorStatus
            values[k] = str(s[k])
        d.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [d]
        self.pub_diag.publish(arr)


def _serve(node) -> int:
    while rclpy.ok() and node.pump.thread.is_alive():
        rclpy.spin_once(node, timeout_sec=0.2)
    return 1 if rclpy.ok() else 0   # the pump died (logged)


def _summary(node) -> str:
    s = node.core.status()
    return (f"estimated {s['samples_estimated']} samples; incomplete dropped "
            f"{s['incomplete_dropped']}, late {s['late_parts']}, duplicate {s['duplicate_parts']}, "
            f"bad {s['bad_size_parts'] + s['nonfinite_parts'] + s['bad_name_parts']}; step "
            f"median {s['step_ms_median']:.3f} ms, p99 {s['step_ms_p99']:.3f} ms")


def main(args=None) -> int:
    return run_node(EstimatorNode, "flexobs_estimator", args=args, serve=_serve, summary=_summary)


if __name__ == "__main__":
    sys.exit(main())
